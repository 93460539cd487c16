"""Threads that work beside the control loop (a source's decoder or camera reader, the tub
writer) run at a lower CPU priority than the loop's own thread. The frame preparer's worker
is the exception: the loop waits for its copies, so it runs at the loop's priority
(mac_runtime.frame_prep).

Why: on a 2-core board these threads and the loop's thread are often runnable at once, and
with equal priority the kernel's fair scheduler may run a background thread for a whole
time slice (milliseconds) while the loop waits: on a 2-core VM this alone put the loop's
overhead p99 in a wall-clock `mac-run` at 1.7-3.2 ms, against 0.5-1.3 ms with the
background threads at nice +10 (docs/embedded.md). The background work is small and has
the rest of the period to run.

How: each background thread, as it starts, raises its own nice value by
`BACKGROUND_NICE_STEP` (Linux keeps nice per thread; an unprivileged process may always
lower its own priority). A thread that inherited a real-time policy from `mac-run
--realtime-priority` (mac_runtime.scheduling) first drops to the normal policy, so that the
loop's real-time thread always comes first. Elsewhere than Linux, or where the OS refuses,
the thread runs unchanged.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable

BACKGROUND_NICE_STEP = 10
NICE_MAX = 19  # the lowest priority Linux has


def lower_current_thread() -> bool:
    """Lower the calling thread's CPU priority below the loop's; True if it was lowered."""
    # Only Linux keeps nice per thread; elsewhere setpriority's PRIO_PROCESS takes the id
    # for a process's.
    if not sys.platform.startswith("linux"):
        return False
    thread = threading.get_native_id()
    try:
        if os.sched_getscheduler(thread) != os.SCHED_OTHER:
            os.sched_setscheduler(thread, os.SCHED_OTHER, os.sched_param(0))
        nice = os.getpriority(os.PRIO_PROCESS, thread)
        os.setpriority(os.PRIO_PROCESS, thread, min(nice + BACKGROUND_NICE_STEP, NICE_MAX))
    except OSError:
        return False
    return True


def background_thread(target: Callable[[], None], name: str) -> threading.Thread:
    """A daemon thread (not started) that runs `target` at background priority."""

    def run() -> None:
        lower_current_thread()
        target()

    return threading.Thread(target=run, name=name, daemon=True)
