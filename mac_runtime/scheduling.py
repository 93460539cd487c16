"""Process set-up for the car: real-time priority and CPU pinning, where the OS allows.

Both are the loop's settings (`LoopConfig.realtime_priority`, `LoopConfig.cpu_affinity`) but
act on the whole process, so they are applied once by whoever starts the loop (mac-run),
not by the loop itself. Linux keeps both per thread and a new thread inherits its creator's,
so they are applied to every thread that already exists (numpy's and OpenCV's pools start at
import) and to the calling thread, whose later threads inherit them. The threads that work
beside the loop then drop below it as they start (mac_runtime.background).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable

from mac_runtime.loop import LoopConfig


def process_threads() -> list[int]:
    """Thread ids of this process (Linux `/proc/self/task`); [0] (the caller) elsewhere."""
    try:
        return [int(name) for name in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def _for_every_thread(threads: Iterable[int], apply: Callable[[int], None]) -> None:
    """Apply to the caller first (an error there is the user's to see), then to the others;
    a thread that ended meanwhile is no error."""
    apply(0)
    for thread in threads:
        try:
            apply(thread)
        except ProcessLookupError:
            pass


def apply_scheduling(config: LoopConfig) -> dict[str, str]:
    """Real-time priority and CPU pinning where the OS allows; where it does not, skip it
    and say why (the summary reports it)."""
    report: dict[str, str] = {}
    if config.realtime_priority:
        if not hasattr(os, "sched_setscheduler"):
            report["realtime_priority"] = "skipped: not supported on this OS"
        else:
            try:
                priority = os.sched_param(config.realtime_priority)
                _for_every_thread(
                    process_threads(),
                    lambda thread: os.sched_setscheduler(thread, os.SCHED_FIFO, priority),
                )
                report["realtime_priority"] = f"SCHED_FIFO {config.realtime_priority}"
            except OSError as error:
                report["realtime_priority"] = f"skipped: {error.strerror}"
    if config.cpu_affinity:
        if not hasattr(os, "sched_setaffinity"):
            report["cpu_affinity"] = "skipped: not supported on this OS"
        else:
            try:
                cpus = set(config.cpu_affinity)
                _for_every_thread(
                    process_threads(), lambda thread: os.sched_setaffinity(thread, cpus)
                )
                report["cpu_affinity"] = ",".join(str(c) for c in sorted(config.cpu_affinity))
            except OSError as error:
                report["cpu_affinity"] = f"skipped: {error.strerror}"
    return report
