"""The frame ring: always the last T frames, oldest first, in the model's layout, as a
contiguous view, with nothing allocated per push."""

from __future__ import annotations

import sys
import threading
import time
import tracemalloc
from collections import deque

import numpy as np
import pytest

from mac_runtime.contract import make_input_spec
from mac_runtime.preprocess import preprocess_frame, window_to_layout
from mac_runtime.ringbuffer import FrameRing, copy_holding_gil


def random_frame(rng: np.random.Generator, height: int = 6, width: int = 8):
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = rng.uniform(0.0, 12.0, (height, width)).astype(np.float32)
    return rgb, depth


@pytest.mark.parametrize("layout", ["NTCHW", "NCTHW"])
@pytest.mark.parametrize("seq_len", [1, 2, 3, 7])
@pytest.mark.parametrize("channels", ["rgb", "rgbd"])
def test_window_equals_the_last_frames_stacked(layout: str, seq_len: int, channels: str) -> None:
    spec = make_input_spec(layout, seq_len, channels, 6, 8)
    ring = FrameRing(spec)
    reference: deque = deque(maxlen=seq_len)
    rng = np.random.default_rng(seq_len)
    for step in range(3 * seq_len + 11):
        if step == 2 * seq_len + 1:
            ring.reset()
            reference.clear()
        rgb, depth = random_frame(rng)
        if step % 5 == 4 and reference:
            ring.push_again()  # the camera gave nothing new: the same frame again
            reference.append(reference[-1])
        else:
            ring.push(rgb, depth)
            reference.append(preprocess_frame(rgb, depth, spec))
        assert ring.full == (len(reference) == seq_len)
        if ring.full:
            window = ring.window()
            expected = window_to_layout(np.stack(reference), layout)
            assert window.shape == spec.shape
            assert window.flags["C_CONTIGUOUS"]
            np.testing.assert_array_equal(window, expected)
        else:
            with pytest.raises(RuntimeError, match="not full"):
                ring.window()


@pytest.mark.parametrize("layout", ["NTCHW", "NCTHW"])
def test_padding_with_the_first_frame_fills_the_window_at_once(layout: str) -> None:
    spec = make_input_spec(layout, 4, "rgbd", 6, 8)
    ring = FrameRing(spec, pad_with_first_frame=True)
    rng = np.random.default_rng(1)
    first = random_frame(rng)
    ring.push(*first)
    assert ring.full
    one = preprocess_frame(*first, spec)
    np.testing.assert_array_equal(ring.window(), window_to_layout(np.stack([one] * 4), layout))
    second = random_frame(rng)
    ring.push(*second)
    two = preprocess_frame(*second, spec)
    np.testing.assert_array_equal(
        ring.window(), window_to_layout(np.stack([one, one, one, two]), layout)
    )
    ring.reset()
    assert ring.count == 0
    ring.push(*second)  # after a reset, padding starts over from the new first frame
    np.testing.assert_array_equal(ring.window(), window_to_layout(np.stack([two] * 4), layout))


@pytest.mark.parametrize("layout", ["NTCHW", "NCTHW"])
def test_window_is_a_view_into_preallocated_storage(layout: str) -> None:
    spec = make_input_spec(layout, 5, "rgbd", 120, 160)
    ring = FrameRing(spec)
    rng = np.random.default_rng(2)
    frames = [random_frame(rng, 120, 160) for _ in range(8)]
    for frame in frames[:5]:
        ring.push(*frame)
    storage_start = ring.views[0].__array_interface__["data"][0]
    storage_bytes = ring.views[0].nbytes * 2
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for frame in frames[5:]:
            ring.push(*frame)
            window = ring.window()
            address = window.__array_interface__["data"][0]
            assert storage_start <= address < storage_start + storage_bytes
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # A window here is 5 x 307 kB and one preprocessed frame 307 kB: a per-push copy of
    # either would show. What remains is numpy's bounded cast buffer inside
    # preprocess_frame's uint8 -> float multiply (about 130 kB, freed at once).
    frame_bytes = 4 * 120 * 160 * 4
    assert peak - before < frame_bytes


def test_push_again_before_any_frame_is_an_error() -> None:
    ring = FrameRing(make_input_spec("NTCHW", 2, "rgb", 4, 4))
    with pytest.raises(RuntimeError):
        ring.push_again()


def test_copy_holding_gil_copies_whole_frames_strided_units_and_the_rest() -> None:
    rng = np.random.default_rng(5)
    storage = np.zeros((5, 4, 6, 8), np.float32)  # an NCTHW ring: channel planes T apart
    unit = storage[1:5:2, 0]  # a strided (C, H, W) unit, each plane contiguous
    planes = rng.random((2, 6, 8), dtype=np.float32)
    copy_holding_gil(unit, planes)
    np.testing.assert_array_equal(storage[1, 0], planes[0])
    np.testing.assert_array_equal(storage[3, 0], planes[1])
    assert not storage[2].any() and not storage[0].any()  # nothing between the planes
    whole = np.zeros((4, 6, 8), np.float32)
    copy_holding_gil(whole, storage[:, 0, :, :][:4])  # a contiguous target, strided source
    np.testing.assert_array_equal(whole, storage[:4, 0])
    contiguous = rng.random((4, 6, 8), dtype=np.float32)
    copy_holding_gil(whole, contiguous)
    np.testing.assert_array_equal(whole, contiguous)
    copy_holding_gil(whole, contiguous.astype(np.float64))  # another dtype: numpy casts
    np.testing.assert_array_equal(whole, contiguous)
    column = np.zeros((6, 8), np.float32)[:, ::2]  # neither: numpy
    copy_holding_gil(column, np.ones((6, 4), np.float32))
    assert column.all()


def test_copy_holding_gil_keeps_other_threads_out_while_it_copies() -> None:
    """The loop thread's copy must not hand the GIL to a background thread (np.copyto of
    this size does: the premise is checked too)."""
    source = np.ones(16 * 1024 * 1024, np.float32)  # 64 MB: milliseconds to copy
    target = np.empty_like(source)
    counter = [0]
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            counter[0] += 1

    previous = sys.getswitchinterval()
    sys.setswitchinterval(10.0)  # this thread keeps the GIL unless it releases it
    thread = threading.Thread(target=spin, daemon=True)
    try:
        thread.start()
        time.sleep(0.05)  # the spinner runs while this thread sleeps
        advanced = []
        for copy in (np.copyto, copy_holding_gil):
            before = counter[0]
            copy(target, source)
            advanced.append(counter[0] - before)
    finally:
        stop.set()
        sys.setswitchinterval(previous)
        thread.join(timeout=5.0)
    assert advanced[0] > 0  # numpy let the spinner run during its copy
    assert advanced[1] == 0
    np.testing.assert_array_equal(target, source)
