"""Threads beside the loop run at a lower CPU priority than the loop's own thread
(`mac_runtime.background`), except the frame preparer's worker, which the loop waits for."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mac_runtime import background, frame_prep
from mac_runtime.background import BACKGROUND_NICE_STEP, NICE_MAX, background_thread
from mac_runtime.clock import VirtualClock
from mac_runtime.contract import make_input_spec
from mac_runtime.frame_prep import FramePreparer
from mac_runtime.replay import ReplaySource
from mac_runtime.ringbuffer import FrameRing
from tests.runtime_fixtures import write_replay_tub

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice")


def run_and_report(target_name: str = "probe") -> dict[str, int]:
    """Start a background thread that reports its own nice value and policy."""
    seen: dict[str, int] = {}

    def probe() -> None:
        thread = threading.get_native_id()
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, thread)
        seen["policy"] = os.sched_getscheduler(thread)

    thread = background_thread(probe, target_name)
    assert thread.daemon and thread.name == target_name
    thread.start()
    thread.join(timeout=5.0)
    return seen


@linux_only
def test_a_background_thread_runs_below_the_thread_that_started_it() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen = run_and_report()
    assert seen["nice"] == min(mine + BACKGROUND_NICE_STEP, NICE_MAX)
    assert seen["policy"] == os.SCHED_OTHER
    # The caller's own priority is untouched (nice is per thread on Linux).
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine


@linux_only
def test_a_refused_change_leaves_the_thread_running(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refuse)
    ran = []
    thread = background_thread(lambda: ran.append(background.lower_current_thread()), "probe")
    thread.start()
    thread.join(timeout=5.0)
    assert ran == [False]


def test_elsewhere_than_linux_nothing_is_changed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    touched = []
    monkeypatch.setattr(os, "setpriority", lambda *args: touched.append(args), raising=False)
    assert background.lower_current_thread() is False and touched == []


@linux_only
def test_a_replay_decodes_at_background_priority(tmp_path: Path) -> None:
    tub = write_replay_tub(tmp_path / "tub", frames=4, depth_m=2.0)
    source = ReplaySource(f"replay:{tub}?loop=true", VirtualClock())
    source.open()
    try:
        decoder = source._thread
        assert decoder is not None and decoder.native_id is not None
        mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert source.wait_decoded(5.0)
        assert os.getpriority(os.PRIO_PROCESS, decoder.native_id) == min(
            mine + BACKGROUND_NICE_STEP, NICE_MAX
        )
    finally:
        source.close()


@linux_only
def test_the_frame_preparer_runs_at_the_loop_threads_priority(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The loop waits for a copy in progress, so the preparer's worker must not run below it:
    only the loop's thread (its `lend`) starts the worker, never a background source thread
    that prepares a frame while the buffers are lent."""
    monkeypatch.setattr(frame_prep, "WORKER_IDLE_S", 0.05)
    spec = make_input_spec("NTCHW", 3, "rgb", 12, 16, "frames")
    preparer = FramePreparer(spec)
    preparer.attach(serves_newest=True)
    ring = FrameRing(spec)
    # Lent with nothing prepared yet: the worker starts, finds no job and ends.
    preparer.lend(ring.next_buffers())
    first = preparer._worker
    assert first is not None
    first.join(timeout=5.0)
    assert preparer._worker is None
    # A frame prepared on a background thread finds the buffers lent and no worker.
    rgb = np.random.default_rng(3).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    source = background_thread(lambda: preparer.prepare(rgb, None), "source")
    source.start()
    source.join(timeout=5.0)
    assert preparer.prepared == 1 and preparer._worker is None
    # The loop's next lend starts the worker at the loop thread's own priority, and it
    # writes the frame.
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    preparer.lend(ring.next_buffers())
    worker = preparer._worker
    assert worker is not None and worker.native_id is not None
    assert os.getpriority(os.PRIO_PROCESS, worker.native_id) == mine
    assert preparer.wait_filled(5.0) and preparer.reclaim(rgb)
