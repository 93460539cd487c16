"""Driving the world directly (no runtime loop): the expert's lap times, and the metrics
document that `mac-sil drive --expert --json` and `mac-sil eval --json` share.

The control loop here is the simplest one: every 1/control_hz of simulated time the
driver sees the true state, and its command reaches the servo and ESC as the pulse
widths the calibration gives. After the laps, a scripted lateral push measures the
response speed (World.recovery_time_s).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sim_harness.world import NS_PER_S, World

DEFAULT_CONTROL_HZ = 20.0
DEFAULT_PUSH_M = 0.3
RESPONSE_WINDOW_S = 6.0

Controller = Callable[[World], tuple[float, float]]


@dataclass(frozen=True)
class DriveResult:
    laps_completed: int
    lap_times_s: list[float]
    off_track_events: int
    collisions: int
    response_s: float | None
    cte_mean_m: float
    sim_time_s: float
    timed_out: bool

    @property
    def deviations(self) -> int:
        return self.off_track_events + self.collisions

    def document(self, loop: dict[str, Any] | None = None) -> dict[str, Any]:
        """The metrics JSON document (keys fixed by the SIL harness's --json)."""
        times = self.lap_times_s
        return {
            "laps_completed": self.laps_completed,
            "lap_times_s": [round(t, 4) for t in times],
            "lap_time_mean_s": round(statistics.fmean(times), 4) if times else None,
            "lap_time_std_s": round(statistics.pstdev(times), 4)
            if len(times) > 1
            else (0.0 if times else None),
            "lap_time_min_s": round(min(times), 4) if times else None,
            "lap_time_max_s": round(max(times), 4) if times else None,
            "deviations": self.deviations,
            "off_track_events": self.off_track_events,
            "collisions": self.collisions,
            "response_s": None if self.response_s is None else round(self.response_s, 4),
            "cte_mean_m": round(self.cte_mean_m, 4),
            "sim_time_s": round(self.sim_time_s, 3),
            "loop": loop,
        }


def mean_abs_cross_track(world: World, until_ns: int | None = None) -> float:
    """Time-average of |cross-track error| over the log (up to until_ns)."""
    errors = [
        abs(error)
        for time_ns, error in zip(world.log.time_ns, world.log.cross_track_m, strict=True)
        if until_ns is None or time_ns <= until_ns
    ]
    return sum(errors) / len(errors) if errors else math.nan


def drive(
    world: World,
    controller: Controller,
    laps: int,
    control_hz: float = DEFAULT_CONTROL_HZ,
    max_time_s: float | None = None,
    push_m: float | None = DEFAULT_PUSH_M,
    on_tick: Callable[[World], None] | None = None,
) -> DriveResult:
    """Drive `laps` laps with `controller(world) -> (steering, throttle)` applied at
    control_hz, then (if push_m) push the car sideways and measure its recovery."""
    if laps < 1:
        raise ValueError("laps must be >= 1")
    period_ns = round(NS_PER_S / control_hz)
    if max_time_s is None:
        max_time_s = 120.0 * laps  # far beyond any sane lap
    deadline_ns = round(max_time_s * NS_PER_S)
    timed_out = False
    while world.laps_completed < laps:
        if world.time_ns >= deadline_ns:
            timed_out = True
            break
        steering, throttle = controller(world)
        world.step_command(period_ns / NS_PER_S, steering, throttle)
        if on_tick is not None:
            on_tick(world)
    laps_end_ns = world.time_ns
    # deviations count the laps only, not the scripted push after them
    off_track_events, collisions = world.off_track_events, world.collisions
    response_s = None
    if push_m and not timed_out:
        world.push(push_m)
        end_ns = world.time_ns + round(RESPONSE_WINDOW_S * NS_PER_S)
        while world.time_ns < end_ns:
            steering, throttle = controller(world)
            world.step_command(period_ns / NS_PER_S, steering, throttle)
        response_s = world.recovery_time_s()
    return DriveResult(
        laps_completed=min(world.laps_completed, laps),
        lap_times_s=list(world.lap_times_s[:laps]),
        off_track_events=off_track_events,
        collisions=collisions,
        response_s=response_s,
        cte_mean_m=mean_abs_cross_track(world, laps_end_ns),
        sim_time_s=world.time_s,
        timed_out=timed_out,
    )


def drive_expert(world: World, laps: int, **options: Any) -> DriveResult:
    """The expert driver's laps on this world (see `drive` for the options)."""
    from sim_harness.expert import ExpertDriver

    driver = ExpertDriver(world.track, world.params)
    return drive(world, lambda w: driver.control(w.state), laps, **options)
