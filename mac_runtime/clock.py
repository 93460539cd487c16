"""Injected clocks. Steps never read time themselves; they are given `now_ns`.

`WallClock` is the car's monotonic clock. `VirtualClock` is advanced by whoever owns it
(the SIL harness in lockstep, tests), so runs are deterministic and faster than real time.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def sleep_until(self, deadline_ns: int) -> None: ...


class WallClock:
    """Monotonic wall clock. Sleeps coarsely, then spins for the last `spin_ns` so the
    wake-up lands on the deadline rather than one scheduler quantum after it."""

    def __init__(self, spin_ns: int = 0) -> None:
        if spin_ns < 0:
            raise ValueError("spin_ns must be >= 0")
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        remaining = deadline_ns - time.monotonic_ns() - self.spin_ns
        if remaining > 0:
            time.sleep(remaining / 1e9)
        while time.monotonic_ns() < deadline_ns:
            pass


class VirtualClock:
    """A clock that only moves when told to. `sleep_until` jumps straight to the deadline."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = start_ns

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        if deadline_ns > self._now_ns:
            self._now_ns = deadline_ns
            # A real sleep lets the other threads (a source's decoder, the frame preparer,
            # the tub writer) run while the loop waits; so does this one, taking no time.
            time.sleep(0)

    def advance(self, duration_ns: int) -> None:
        if duration_ns < 0:
            raise ValueError("a clock cannot go backwards")
        self._now_ns += duration_ns
