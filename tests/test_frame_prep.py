"""Preprocessing ahead of the tick (`mac_runtime.frame_prep`): a source's thread prepares
each frame for the pilot; the pilot's input is bit for bit what its own push makes."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mac_runtime import frame_prep
from mac_runtime.bridge import NullBridge
from mac_runtime.clock import VirtualClock
from mac_runtime.contract import make_input_spec
from mac_runtime.frame_prep import FramePreparer
from mac_runtime.governor import SafetyLimits
from mac_runtime.loop import ControlLoop, LoopConfig
from mac_runtime.messages import RgbdFrame
from mac_runtime.pilot import load_pilot
from mac_runtime.preprocess import preprocess_frame
from mac_runtime.replay import ReplaySource
from mac_runtime.ringbuffer import FrameRing
from mac_runtime.telemetry import MemoryTelemetry
from tests.onnx_models import mean_channel_model
from tests.runtime_fixtures import write_replay_tub

RNG = np.random.default_rng(11)


def random_frame(height: int = 12, width: int = 16) -> tuple[np.ndarray, np.ndarray]:
    rgb = RNG.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = (RNG.random((height, width), dtype=np.float32) * 12.0 - 1.0).astype(np.float32)
    return rgb, depth


@pytest.mark.parametrize("layout", ["NTCHW", "NCTHW"])
@pytest.mark.parametrize("size", [(12, 16), (24, 30)])  # the same size, and resized
def test_prepared_planes_are_what_push_would_compute(layout: str, size: tuple[int, int]) -> None:
    spec = make_input_spec(layout, 3, "rgbd", 12, 16, "frames", depth_clip_m=(0.2, 8.0))
    preparer = FramePreparer(spec)
    rgb, depth = random_frame(*size)
    preparer.prepare(rgb, depth)
    planes = preparer.take(rgb)
    assert planes is not None and planes.dtype == np.float32
    np.testing.assert_array_equal(planes, preprocess_frame(rgb, depth, spec))


@pytest.mark.parametrize("layout", ["NTCHW", "NCTHW"])
def test_a_ring_fed_prepared_frames_holds_the_same_windows(layout: str) -> None:
    spec = make_input_spec(layout, 3, "rgbd", 12, 16, "frames")
    direct, prepared = FrameRing(spec), FrameRing(spec)
    preparer = FramePreparer(spec)
    for _ in range(20):  # past several wraps of the mirrored ring
        rgb, depth = random_frame()
        direct.push(rgb, depth)
        preparer.prepare(rgb, depth)
        prepared.push_prepared(preparer.take(rgb))
        if direct.full:
            np.testing.assert_array_equal(direct.window(), prepared.window())


def test_take_matches_the_very_array_and_drops_older_frames() -> None:
    spec = make_input_spec("NTCHW", 3, "rgb", 12, 16, "frames")
    preparer = FramePreparer(spec)
    frames = [random_frame()[0] for _ in range(4)]
    for rgb in frames:
        preparer.prepare(rgb, None)
    assert preparer.take(frames[0].copy()) is None  # equal pixels, another array
    assert preparer.take(frames[2]) is not None
    # The loop never goes back: frames before the one taken are gone, later ones stay.
    assert preparer.take(frames[0]) is None and preparer.take(frames[1]) is None
    assert preparer.take(frames[3]) is not None
    assert preparer.take(frames[3]) is None  # taken once
    assert preparer.taken == 2 and preparer.prepared == 4


def test_capacity_bounds_what_is_kept() -> None:
    spec = make_input_spec("NTCHW", 3, "rgb", 12, 16, "frames")
    preparer = FramePreparer(spec, capacity=3)
    frames = [random_frame()[0] for _ in range(10)]
    for rgb in frames:
        preparer.prepare(rgb, None)
    assert len(preparer._prepared) == 3
    assert [preparer.take(rgb) is not None for rgb in frames] == [False] * 7 + [True] * 3
    with pytest.raises(ValueError, match="capacity"):
        FramePreparer(spec, capacity=0)


@pytest.mark.parametrize(
    "rgb, depth",
    [
        (np.zeros((12, 16, 3), np.uint8), None),  # a depth model, a frame without depth
        (np.zeros((12, 16), np.uint8), np.zeros((12, 16), np.float32)),  # no colour axis
        (np.zeros((0, 16, 3), np.uint8), np.zeros((0, 16), np.float32)),  # empty
        (np.zeros((12, 16, 3), object), np.zeros((12, 16), np.float32)),  # wrong type
    ],
)
def test_a_frame_the_spec_cannot_take_is_left_to_the_pilot(rgb, depth) -> None:
    """On the source's thread nothing raises: the pilot's own push reports the problem."""
    spec = make_input_spec("NTCHW", 3, "rgbd", 12, 16, "frames")
    preparer = FramePreparer(spec)
    preparer.prepare(rgb, depth)
    assert preparer.failed == 1 and preparer.take(rgb) is None


def test_prepare_and_take_from_two_threads() -> None:
    spec = make_input_spec("NCTHW", 3, "rgbd", 12, 16, "frames")
    preparer = FramePreparer(spec, capacity=4)
    frames = [random_frame() for _ in range(200)]
    done = threading.Event()

    def source() -> None:
        for rgb, depth in frames:
            preparer.prepare(rgb, depth)
        done.set()

    thread = threading.Thread(target=source)
    thread.start()
    checked = 0
    while not done.is_set() or checked < 1:
        for rgb, depth in frames[-4:] if done.is_set() else frames:
            planes = preparer.take(rgb)
            if planes is not None:
                np.testing.assert_array_equal(planes, preprocess_frame(rgb, depth, spec))
                checked += 1
        if done.is_set():
            break
    thread.join()
    assert checked >= 1


def run_replay(model: Path, tub: Path, ticks: int, ahead: bool) -> tuple[list, FramePreparer]:
    clock = VirtualClock()
    pilot = load_pilot(model)
    if not ahead:
        pilot.preparer = None
    source = ReplaySource(f"replay:{tub}?loop=true", clock)
    telemetry = MemoryTelemetry()
    loop = ControlLoop(
        LoopConfig(),
        pilot,
        source,
        NullBridge("null://", clock),
        clock,
        SafetyLimits(),
        telemetry,
        stopwatch=lambda: 0,  # statistics only; keep the records free of timing
    )
    original_take = source._take

    def take_when_decoded(position: int):
        source.wait_decoded(5.0)  # let the decoder (and the preparer) run ahead
        if pilot.preparer is not None:
            pilot.preparer.wait_filled(5.0)  # and the next frame reach the ring in place
        return original_take(position)

    source._take = take_when_decoded
    try:
        loop.run(ticks=ticks)
    finally:
        source.close()
    outputs = [(r.tick, r.raw_steering, r.raw_throttle, r.command) for r in telemetry.records]
    return outputs, pilot.preparer


def test_the_loop_drives_the_same_with_frames_prepared_ahead(tmp_path: Path) -> None:
    """A real ONNX pilot on a replay that decodes ahead on its thread: with the preparer the
    frames arrive preprocessed, and every raw output and command is what the pilot's own
    preprocessing gives."""
    tub = write_replay_tub(tmp_path / "tub", frames=25, depth_m=3.0)
    model = mean_channel_model(tmp_path / "mean.onnx", steering_time=0)
    ahead, preparer = run_replay(model, tub, 60, ahead=True)
    alone, _ = run_replay(model, tub, 60, ahead=False)
    assert ahead == alone
    assert any(raw is not None for _, raw, _, _ in ahead)
    assert preparer.taken >= 50  # nearly every frame came prepared (first: decoded at open)
    assert preparer.in_place >= 45  # and written into the ring ahead of its push


def test_a_pilot_push_uses_a_prepared_frame_once(tmp_path: Path) -> None:
    model = mean_channel_model(tmp_path / "mean.onnx")
    pilot = load_pilot(model)
    rgb, depth = random_frame()
    pilot.preparer.prepare(rgb, depth)
    pilot.push(RgbdFrame(0, 0, rgb, depth))
    assert pilot.preparer.taken == 1
    rgb2, depth2 = random_frame()
    pilot.push(RgbdFrame(1, 1, rgb2, depth2))  # not prepared: preprocessed in push
    assert pilot.preparer.taken == 1
    pilot.push(RgbdFrame(2, 2, rgb2, depth2))
    reference = FrameRing(pilot.contract.input)
    for frame in ((rgb, depth), (rgb2, depth2), (rgb2, depth2)):
        reference.push(*frame)
    np.testing.assert_array_equal(pilot.ring.window(), reference.window())


# --- in place: the preparer's worker writes the next frame into the pilot's ring ----------


def lend_and_fill(preparer: FramePreparer, ring: FrameRing) -> bool:
    buffers = ring.next_buffers()
    assert buffers is not None
    preparer.lend(buffers)
    return preparer.wait_filled(5.0)


@pytest.mark.parametrize("layout", ["NTCHW", "NCTHW"])
def test_frames_written_in_place_give_the_same_windows(layout: str) -> None:
    """A replay's order: the frame after the last one taken goes into the ring's next units
    (and their mirror), and the push only advances the ring; every window is bit for bit
    the one the pilot's own preprocessing gives."""
    spec = make_input_spec(layout, 3, "rgbd", 12, 16, "frames")
    direct, in_place = FrameRing(spec), FrameRing(spec)
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=False)
    frames = [random_frame() for _ in range(20)]  # past several wraps of the mirrored ring
    for rgb, depth in frames[:4]:
        preparer.prepare(rgb, depth)
    for index, (rgb, depth) in enumerate(frames):
        if index + 4 < len(frames):
            preparer.prepare(*frames[index + 4])  # the decoder keeps 4 ahead
        direct.push(rgb, depth)
        if index == 0:
            in_place.push_prepared(preparer.take(rgb))
        else:
            assert preparer.reclaim(rgb)
            in_place.push_written()
        if direct.full:
            np.testing.assert_array_equal(direct.window(), in_place.window())
        if index + 1 < len(frames):
            assert lend_and_fill(preparer, in_place)
    assert preparer.in_place == len(frames) - 1 and preparer.taken == len(frames)


def test_a_camera_gets_its_newest_frame_written_and_an_older_one_copied() -> None:
    spec = make_input_spec("NCTHW", 3, "rgbd", 12, 16, "frames")
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=True)
    ring = FrameRing(spec)
    older, newer = random_frame(), random_frame()
    ring.push(*random_frame())
    preparer.prepare(*older)
    preparer.prepare(*newer)
    assert lend_and_fill(preparer, ring)
    # The loop took the older frame after all: not the one written, so the push copies it.
    assert not preparer.reclaim(older[0])
    ring.push_prepared(preparer.take(older[0]))
    np.testing.assert_array_equal(ring._targets[1][0], preprocess_frame(*older, spec))
    assert preparer.in_place == 0 and preparer.taken == 1
    # A newer frame that arrives while the buffers are lent replaces the one written.
    preparer.prepare(*random_frame())
    newest = random_frame()
    assert lend_and_fill(preparer, ring)
    preparer.prepare(*newest)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and preparer._holding is not newest[0]:
        time.sleep(0.001)
    assert preparer.reclaim(newest[0]) and preparer.in_place == 1


def test_nothing_is_lent_without_a_source_thread_or_where_the_last_frame_is_still_read() -> None:
    spec = make_input_spec("NCTHW", 3, "rgbd", 12, 16, "frames")
    preparer = FramePreparer(spec)  # never attached: a source without a thread of its own
    ring = FrameRing(spec)
    preparer.prepare(*random_frame())
    preparer.lend(ring.next_buffers())
    assert not preparer.wait_filled(0.05) and preparer._worker is None
    # T = 1 with four channels: the next units overlap the last frame's, which a reused
    # frame (push_again) copies from, so they are never lent.
    single = FrameRing(make_input_spec("NCTHW", 1, "rgbd", 12, 16, "frames"))
    single.push(*random_frame())
    assert single.next_buffers() is None


def test_reclaim_waits_for_a_copy_in_progress_and_a_reset_takes_the_buffers_back() -> None:
    spec = make_input_spec("NTCHW", 3, "rgbd", 120, 160, "frames")
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=False)
    ring = FrameRing(spec)
    rgb, depth = random_frame(120, 160)
    preparer.prepare(rgb, depth)
    copies = []
    original_copyto = np.copyto

    def slow_copyto(destination, source):  # the worker is mid-copy when reclaim comes
        time.sleep(0.05)
        original_copyto(destination, source)
        copies.append(threading.current_thread().name)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(np, "copyto", slow_copyto)
        preparer.lend(ring.next_buffers())
        time.sleep(0.01)
        assert preparer.reclaim(rgb)  # waited for the copy, which completed
    assert copies == ["frame preparer"]
    ring.push_written()
    np.testing.assert_array_equal(ring._targets[0][0], preprocess_frame(rgb, depth, spec))
    # A reset while lent: the worker writes nothing after reclaim(None).
    preparer.prepare(*random_frame(120, 160))
    preparer.lend(ring.next_buffers())
    assert preparer.wait_filled(5.0)
    assert not preparer.reclaim(None)
    before = ring._storage.copy()
    preparer.prepare(*random_frame(120, 160))
    time.sleep(0.05)
    np.testing.assert_array_equal(ring._storage, before)


def worker_copies_slowly(patch: pytest.MonkeyPatch, seconds: float) -> None:
    """Every np.copyto on the preparer's worker takes `seconds` longer (others do not)."""
    original_copyto = np.copyto

    def slow_copyto(destination, source):
        if threading.current_thread().name == "frame preparer":
            time.sleep(seconds)
        original_copyto(destination, source)

    patch.setattr(np, "copyto", slow_copyto)


def test_a_frame_arriving_while_reclaim_waits_is_not_written_after_it() -> None:
    """A camera frame comes while the worker copies the one before and the push waits for
    that copy: the worker must not start on the newer frame once the push has the units."""
    spec = make_input_spec("NTCHW", 3, "rgbd", 120, 160, "frames")
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=True)
    ring = FrameRing(spec)
    rgb, depth = random_frame(120, 160)
    preparer.prepare(rgb, depth)
    newer = random_frame(120, 160)
    with pytest.MonkeyPatch.context() as patch:
        worker_copies_slowly(patch, 0.05)
        preparer.lend(ring.next_buffers())
        time.sleep(0.01)  # the worker is copying `rgb`
        camera = threading.Timer(0.01, preparer.prepare, newer)
        camera.start()
        assert preparer.reclaim(rgb)  # waited for the copy in progress
        camera.join()
        before = ring._storage.copy()
        time.sleep(0.15)
    np.testing.assert_array_equal(ring._storage, before)
    np.testing.assert_array_equal(ring._targets[0][0], preprocess_frame(rgb, depth, spec))


def test_a_detach_on_the_source_thread_during_a_copy_leaves_nothing_written_or_lent() -> None:
    """The source closes on its own thread while the worker copies: the loop's push must
    still wait for that copy before it writes the units, and no lend survives the detach."""
    spec = make_input_spec("NTCHW", 3, "rgbd", 120, 160, "frames")
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=True)
    ring = FrameRing(spec)
    copying, pushed = random_frame(120, 160), random_frame(120, 160)
    preparer.prepare(*copying)
    with pytest.MonkeyPatch.context() as patch:
        worker_copies_slowly(patch, 0.1)
        preparer.lend(ring.next_buffers())
        time.sleep(0.02)  # the worker is copying
        closing = threading.Thread(target=preparer.detach, name="source")
        closing.start()
        time.sleep(0.01)  # the detach waits for the copy
        assert not preparer.reclaim(pushed[0])
        assert not preparer._writing  # the push's own write comes after the worker's
        ring.push(*pushed)
        preparer.lend(ring.next_buffers())  # ignored: detached
        closing.join()
        time.sleep(0.15)
    assert preparer._lent is None and preparer._job is None and not preparer.attached
    np.testing.assert_array_equal(ring._targets[0][0], preprocess_frame(*pushed, spec))


def camera_preparer_with_a_frame() -> tuple[FramePreparer, FrameRing, np.ndarray]:
    """A preparer attached as a camera's, its ring, and one RGB frame prepared."""
    spec = make_input_spec("NTCHW", 3, "rgb", 12, 16, "frames")
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=True)
    rgb, _ = random_frame()
    preparer.prepare(rgb, None)
    return preparer, FrameRing(spec), rgb


def test_the_worker_ends_once_idle(monkeypatch: pytest.MonkeyPatch) -> None:
    """After a run the last lent buffers are never taken back: the worker must not live on
    (it holds the pilot's ring); the next lend starts it again."""
    monkeypatch.setattr(frame_prep, "WORKER_IDLE_S", 0.05)
    preparer, ring, rgb = camera_preparer_with_a_frame()
    preparer.lend(ring.next_buffers())
    assert preparer.wait_filled(5.0)
    worker = preparer._worker
    worker.join(timeout=5.0)
    assert not worker.is_alive() and preparer._worker is None
    assert preparer.reclaim(rgb)  # what it wrote before ending is still good
    rgb2, _ = random_frame()
    preparer.prepare(rgb2, None)
    preparer.lend(ring.next_buffers())
    assert preparer.wait_filled(5.0) and preparer.reclaim(rgb2)


class WorkerNotWoken:
    """The preparer's wake-up lock, with every release swallowed: the worker has been handed
    a job but has not woken for it yet (the loop thread still holds the GIL)."""

    def __init__(self, real) -> None:
        self.real = real
        self.releases = 0

    def release(self) -> None:
        self.releases += 1

    def acquire(self, timeout: float = -1) -> bool:
        return self.real.acquire(timeout=timeout)


def test_a_copy_the_worker_has_not_begun_is_called_off_not_waited_for() -> None:
    preparer, ring, rgb = camera_preparer_with_a_frame()
    asleep = WorkerNotWoken(preparer._go)
    preparer._go = asleep
    preparer.lend(ring.next_buffers())
    assert asleep.releases == 1 and preparer._job is not None
    started = time.monotonic()
    assert not preparer.reclaim(rgb)  # the push copies it itself
    assert time.monotonic() - started < 1.0
    assert preparer._job is None and preparer.in_place == 0
    ring.push_prepared(preparer.take(rgb))
    # The worker wakes late, finds its job called off, and writes nothing.
    before = ring._storage.copy()
    preparer._go = asleep.real
    asleep.real.release()
    time.sleep(0.05)
    np.testing.assert_array_equal(ring._storage, before)
    # The next lend is served as usual.
    rgb2, _ = random_frame()
    preparer.prepare(rgb2, None)
    preparer.lend(ring.next_buffers())
    assert preparer.wait_filled(5.0) and preparer.reclaim(rgb2) and preparer.in_place == 1


def test_a_copy_that_fails_is_not_taken_for_the_frame() -> None:
    preparer, ring, rgb = camera_preparer_with_a_frame()
    original_copyto = np.copyto

    def half_then_fail(destination, source):
        destination[0] = source[0]  # part of the frame written, then an error
        raise MemoryError("simulated")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(np, "copyto", half_then_fail)
        preparer.lend(ring.next_buffers())
        deadline = time.monotonic() + 5.0
        while preparer.fill_errors == 0 and time.monotonic() < deadline:
            time.sleep(0.001)
    assert preparer.fill_errors == 1
    assert not preparer.reclaim(rgb)  # the push copies the frame itself
    assert original_copyto is np.copyto
    # The next lend starts a worker again.
    rgb2, _ = random_frame()
    preparer.prepare(rgb2, None)
    preparer.lend(ring.next_buffers())
    assert preparer.wait_filled(5.0) and preparer.reclaim(rgb2)


def test_a_closed_source_detaches_its_preparer(tmp_path: Path) -> None:
    tub = write_replay_tub(tmp_path / "tub", frames=6, depth_m=3.0)
    spec = make_input_spec("NCTHW", 3, "rgbd", 12, 16, "frames")
    preparer = FramePreparer(spec)
    source = ReplaySource(f"replay:{tub}?loop=true", VirtualClock())
    source.set_preparer(preparer)
    assert preparer.attached and not preparer.serves_newest
    source.open()
    assert source.wait_decoded(5.0)
    source.close()
    assert not preparer.attached and preparer.take(np.zeros(1)) is None
    ring = FrameRing(spec)
    preparer.lend(ring.next_buffers())  # ignored: no source prepares any more
    assert not preparer.wait_filled(0.05)


def test_the_window_is_not_read_twice_once_its_units_are_lent(tmp_path: Path) -> None:
    model = mean_channel_model(tmp_path / "mean.onnx")
    pilot = load_pilot(model)
    pilot.preparer.attach(serves_newest=True)
    for sequence in range(3):
        pilot.push(RgbdFrame(sequence, sequence, *random_frame()))
    pilot.infer()
    with pytest.raises(RuntimeError, match="without a push"):
        pilot.infer()
    with pytest.raises(RuntimeError, match="without a push"):
        pilot.inference_feeds()
    pilot.push(RgbdFrame(3, 3, *random_frame()))
    pilot.infer()  # readable again
    pilot.reset()
