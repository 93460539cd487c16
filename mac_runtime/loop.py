"""The fixed-latency control loop: one tick every 1/rate_hz on absolute deadlines.

One tick (DESIGN.md "One tick, end to end"):

1. wait for the tick's deadline `start + k * period` (absolute, so no drift);
2. read the bridge's health (its e-stop flag latches the governor) and the source's newest
   frame;
3. frame policy (`classify_frame`, pure):
   - no frame yet                      -> neutral, NO_FRAME
   - frame older than `stale_ms`       -> neutral, STALE_FRAME, and the pilot forgets its
                                          history (it refills before driving again)
   - same frame as last tick           -> pushed again (DonkeyCar appends a frame every loop
                                          whether or not the camera produced one), counted
                                          in `reused_frames`
   - new frame                         -> pushed; a gap in the sequence numbers is counted,
                                          and resets pilots with `resets_on_gap`
4. start-up policy: `neutral` keeps the car neutral (WARMUP) until the pilot is ready;
   `pad` fills the pilot's history with copies of the first frame (DonkeyCar) so it drives
   from the first frame;
5. infer, hand the result to the safety governor (`mac_runtime.governor.govern`, pure);
6. a command carrying the pilot's output is emitted at the frame's capture time + the fixed
   latency (`latency_ms`); overrides (neutral) go out at once; inference that finishes after
   that emit time is a deadline miss (the governor holds, then neutralises);
7. write the tick record (telemetry), then pick the next deadline: a tick whose deadline has
   already passed is skipped and counted, never run late in a burst.

Time: every wait and every timestamp goes through the injected `Clock` (`now_ns`,
`sleep_until`), so the same loop runs on the car's wall clock and in lockstep with a
simulator whose clock advances the world inside `sleep_until`. Durations of computation for
the statistics (`infer_ms`, `overhead_ms`) come from a separate `stopwatch` (process
performance counter by default); it decides nothing, so lockstep runs stay deterministic and
still report what the computation really cost.

Ownership: whoever builds the loop creates the source and the bridge. `run()` opens them if
they are not open yet (the source first, then checks the pilot against it, and only then
the bridge, so a start-up error moves nothing), and ends by sending neutral with reason
SHUTDOWN. Closing them (the bridge's close sends neutral once more) is the caller's job.
"""

from __future__ import annotations

import enum
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_bridge.bridge import MotorBridge
from mac_runtime.clock import Clock
from mac_runtime.errors import UserError
from mac_runtime.governor import GovernorInput, GovernorState, SafetyLimits, govern
from mac_runtime.messages import Reason, RgbdFrame
from mac_runtime.policy import Pilot
from mac_runtime.sources import FrameSource
from mac_runtime.telemetry import Telemetry, TickRecord

START_POLICIES = ("neutral", "pad")
PAD_PUSH_LIMIT = 10_000  # a pilot that is still not ready after this many pads never will be
ERRORS_KEPT = 5  # inference error messages kept for the summary

# Reasons whose command carries the pilot's output: emitted at capture + latency.
PILOT_REASONS = frozenset({Reason.OK, Reason.CLAMPED, Reason.SLEW})


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 20.0  # DonkeyCar's DRIVE_LOOP_HZ
    # Command emitted this long after its frame's capture; must leave room for frame age
    # plus inference and stay below one period.
    latency_ms: float = 40.0
    # A frame older than this at tick start is stale (4 ticks at 20 Hz).
    stale_ms: float = 200.0
    spin_ms: float = 1.0  # busy-wait tail before each deadline (the wall clock's spin)
    start_policy: str = "neutral"  # one of START_POLICIES
    realtime_priority: int = 0  # SCHED_FIFO priority 1-99; 0 leaves the scheduler alone
    cpu_affinity: tuple[int, ...] = ()  # CPUs to pin the process to; () leaves it alone

    def __post_init__(self) -> None:
        for name in ("rate_hz", "latency_ms", "stale_ms", "spin_ms"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name}: must be finite")
        if not 0.0 < self.rate_hz <= 1000.0:
            raise ValueError(f"rate_hz: {self.rate_hz} outside (0, 1000]")
        period_ms = 1000.0 / self.rate_hz
        if not 0.0 <= self.latency_ms < period_ms:
            raise ValueError(
                f"latency_ms: {self.latency_ms} must be >= 0 and below the tick period "
                f"({period_ms:g} ms at {self.rate_hz:g} Hz)"
            )
        if not self.stale_ms > 0.0:
            raise ValueError(f"stale_ms: {self.stale_ms}; need > 0")
        if not 0.0 <= self.spin_ms < period_ms:
            raise ValueError(f"spin_ms: {self.spin_ms} must be >= 0 and below the tick period")
        if self.start_policy not in START_POLICIES:
            raise ValueError(f"start_policy: {self.start_policy!r}; use one of {START_POLICIES}")
        if isinstance(self.realtime_priority, bool) or not isinstance(self.realtime_priority, int):
            raise ValueError("realtime_priority: expected an integer")
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority: {self.realtime_priority} outside 0-99")
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in self.cpu_affinity):
            raise ValueError(f"cpu_affinity: {list(self.cpu_affinity)}; expected CPU numbers")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    @property
    def latency_ns(self) -> int:
        return round(self.latency_ms * 1e6)

    @property
    def stale_ns(self) -> int:
        return round(self.stale_ms * 1e6)


# --- the frame policy (pure) -----------------------------------------------------------------
class FrameStatus(enum.Enum):
    NONE = "none"
    STALE = "stale"
    REUSED = "reused"
    NEW = "new"
    GAP = "gap"  # new, with frames missing since the last one


def classify_frame(
    frame: RgbdFrame | None, now_ns: int, last_sequence: int | None, stale_ns: int
) -> FrameStatus:
    """What the loop should make of the source's newest frame at `now_ns`."""
    if frame is None:
        return FrameStatus.NONE
    if now_ns - frame.capture_ns > stale_ns:
        return FrameStatus.STALE
    if last_sequence is not None and frame.sequence == last_sequence:
        return FrameStatus.REUSED
    if last_sequence is not None and frame.sequence > last_sequence + 1:
        return FrameStatus.GAP
    return FrameStatus.NEW


def next_tick_after(tick: int, now_ns: int, start_ns: int, period_ns: int) -> int:
    """The next tick to run after `tick`, at `now_ns`: the first whose deadline has not
    passed yet (a deadline exactly now still counts). Ticks in between are skipped."""
    first_not_passed = -((start_ns - now_ns) // period_ns)  # ceil((now - start) / period)
    return max(tick + 1, first_not_passed)


# --- statistics ------------------------------------------------------------------------------
class _Samples:
    """A growable int64 sample array (doubling), so recording allocates almost never."""

    def __init__(self, capacity: int = 4096) -> None:
        self._values = np.zeros(capacity, dtype=np.int64)
        self._count = 0

    def add(self, value: int) -> None:
        if self._count == len(self._values):
            self._values = np.concatenate([self._values, np.zeros_like(self._values)])
        self._values[self._count] = value
        self._count += 1

    def values(self) -> np.ndarray:
        return self._values[: self._count]


@dataclass(frozen=True)
class Percentiles:
    """p50 / p99 / max (and mean, count) of one quantity; None when nothing was measured."""

    p50: float | None
    p99: float | None
    max: float | None
    mean: float | None
    count: int

    @classmethod
    def of(cls, values_ns: np.ndarray, unit_ns: float) -> Percentiles:
        if len(values_ns) == 0:
            return cls(None, None, None, None, 0)
        scaled = values_ns.astype(np.float64) / unit_ns
        p50, p99 = np.percentile(scaled, [50.0, 99.0])
        return cls(
            round(float(p50), 4),
            round(float(p99), 4),
            round(float(scaled.max()), 4),
            round(float(scaled.mean()), 4),
            len(values_ns),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "p50": self.p50,
            "p99": self.p99,
            "max": self.max,
            "mean": self.mean,
            "count": self.count,
        }


@dataclass(frozen=True)
class LoopSummary:
    """What a run did. `ticks` counts control ticks run; the closing shutdown command is
    counted under `reasons['shutdown']` (and written to telemetry) but not in `ticks`."""

    ticks: int
    inferences: int
    skipped_ticks: int
    deadline_misses: int
    reused_frames: int
    sequence_gaps: int
    infer_ms: Percentiles
    overhead_ms: Percentiles  # loop work per tick outside inference, telemetry included
    telemetry_ms: Percentiles
    emit_lateness_us: Percentiles  # actual - intended emit time, pilot commands only
    wake_lateness_us: Percentiles  # tick start - its deadline
    frame_age_ms: Percentiles  # tick start - capture of the frame it used
    reasons: dict[str, int]
    duration_s: float  # on the loop's clock
    rate_hz: float
    first_emit_ns: int | None = None  # loop clock time of the first command sent
    errors: tuple[str, ...] = ()  # first inference errors, for the log
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The `--summary` JSON document."""
        document: dict[str, Any] = {
            "ticks": self.ticks,
            "inferences": self.inferences,
            "skipped_ticks": self.skipped_ticks,
            "deadline_misses": self.deadline_misses,
            "reused_frames": self.reused_frames,
            "sequence_gaps": self.sequence_gaps,
            "infer_ms": self.infer_ms.to_dict(),
            "overhead_ms": self.overhead_ms.to_dict(),
            "telemetry_ms": self.telemetry_ms.to_dict(),
            "emit_lateness_us": self.emit_lateness_us.to_dict(),
            "wake_lateness_us": self.wake_lateness_us.to_dict(),
            "frame_age_ms": self.frame_age_ms.to_dict(),
            "reasons": dict(self.reasons),
            "duration_s": self.duration_s,
            "rate_hz": self.rate_hz,
            "achieved_hz": round((self.ticks + self.skipped_ticks) / self.duration_s, 4)
            if self.duration_s > 0
            else None,
            "first_emit_ns": self.first_emit_ns,
            "errors": list(self.errors),
        }
        document.update(self.extra)
        return document

    def text(self) -> str:
        """A few lines for a person."""

        def line(name: str, stats: Percentiles, unit: str) -> str:
            if stats.count == 0:
                return f"  {name:<17} -"
            return (
                f"  {name:<17} p50 {stats.p50:.3f}  p99 {stats.p99:.3f}  max {stats.max:.3f} {unit}"
            )

        reasons = ", ".join(f"{name} {count}" for name, count in sorted(self.reasons.items()))
        return "\n".join(
            [
                f"ticks {self.ticks} ({self.duration_s:.2f} s at {self.rate_hz:g} Hz), "
                f"inferences {self.inferences}, skipped {self.skipped_ticks}, "
                f"deadline misses {self.deadline_misses}, reused frames {self.reused_frames}",
                line("inference", self.infer_ms, "ms"),
                line("loop overhead", self.overhead_ms, "ms"),
                line("emit lateness", self.emit_lateness_us, "us"),
                line("frame age", self.frame_age_ms, "ms"),
                f"  reasons: {reasons}",
            ]
        )


# --- start-up checks ------------------------------------------------------------------------
def check_compatible(pilot: Pilot, source: FrameSource) -> None:
    """Refuse a pilot/source pair that cannot work, before the first tick. The source must
    be open (its frame size is known then)."""
    model = pilot.describe().get("model", pilot.name)
    if pilot.requires_depth and not source.has_depth:
        raise UserError(
            f"source {source.url} gives RGB only but model {model} needs depth (channel 'd'); "
            "use an RGB-D source (realsense:, sim:, a replay tub with depth) or an RGB model"
        )
    if pilot.frame_size is not None:
        height, width = source.frame_size
        want_height, want_width = pilot.frame_size
        if (height, width) != (want_height, want_width):
            raise UserError(
                f"source {source.url} gives {height}x{width} frames (height x width) but model "
                f"{model} expects {want_height}x{want_width}; use a source of that size or set "
                "model.resize = true (--resize)"
            )


# --- the loop -------------------------------------------------------------------------------
class ControlLoop:
    def __init__(
        self,
        config: LoopConfig,
        pilot: Pilot,
        source: FrameSource,
        bridge: MotorBridge,
        clock: Clock,
        limits: SafetyLimits,
        telemetry: Telemetry | None = None,
        stopwatch: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        self.config = config
        self.pilot = pilot
        self.source = source
        self.bridge = bridge
        self.clock = clock
        self.limits = limits
        self.telemetry = telemetry
        self.stopwatch = stopwatch
        self.governor_state = GovernorState()
        self._stop_requested = False
        self._estop_requested = False
        self._rearm_requested = False

    # --- requests from signal handlers or other threads (plain flag writes) --------------
    def request_stop(self) -> None:
        """Finish the current tick, send neutral (SHUTDOWN) and return from run()."""
        self._stop_requested = True

    def request_estop(self) -> None:
        """Latch the e-stop: neutral from the next tick until re-armed."""
        self._estop_requested = True

    def request_rearm(self) -> None:
        """Clear a latched e-stop (ignored while the bridge still reports one)."""
        self._rearm_requested = True

    # --- start-up -------------------------------------------------------------------------
    def open(self) -> None:
        """Open the source, check the pilot against it, then open the bridge."""
        self.source.open()
        check_compatible(self.pilot, self.source)
        self.bridge.open()

    # --- running --------------------------------------------------------------------------
    def run(
        self,
        ticks: int | None = None,
        duration_s: float | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> LoopSummary:
        """Run until `ticks` ticks ran, `duration_s` passed on the loop's clock,
        `should_stop()` is true or `request_stop()` was called; then send neutral
        (SHUTDOWN), also when something raised. `should_stop` is called once before each
        tick, so it doubles as a per-tick hook (scripted events in a simulation)."""
        if ticks is not None and ticks < 0:
            raise ValueError("ticks must be >= 0")
        self.open()
        config = self.config
        clock = self.clock
        period = config.period_ns
        stats = _RunStats()
        start_ns = clock.now_ns()
        end_ns = None if duration_s is None else start_ns + round(duration_s * 1e9)
        tick = 0
        skipped_before = 0
        last_tick = -1
        try:
            while True:
                if should_stop is not None and should_stop():
                    break
                if self._stop_requested or (ticks is not None and stats.ticks >= ticks):
                    break
                deadline = start_ns + tick * period
                if end_ns is not None and deadline >= end_ns:
                    break
                stats.skipped += skipped_before  # counted once the tick after them runs
                clock.sleep_until(deadline)
                self._tick(tick, deadline, skipped_before, stats)
                last_tick = tick
                following = next_tick_after(tick, clock.now_ns(), start_ns, period)
                skipped_before = following - tick - 1
                tick = following
        finally:
            self._shutdown(last_tick + 1, stats)
        return stats.summary(config, clock.now_ns() - start_ns)

    def _tick(self, tick: int, deadline: int, skipped_before: int, stats: _RunStats) -> None:
        clock = self.clock
        stopwatch = self.stopwatch
        pilot = self.pilot
        config = self.config
        now = clock.now_ns()
        work_started = stopwatch()
        stats.wake_lateness.add(now - deadline)

        health = self.bridge.health()
        estop = health.estop or self._estop_requested
        self._estop_requested = False
        rearm = self._rearm_requested and not health.estop
        self._rearm_requested = False
        link_down = not health.connected
        will_override = estop or link_down or (self.governor_state.estop_latched and not rearm)

        frame = self.source.latest()
        status = classify_frame(frame, now, stats.last_sequence, config.stale_ns)
        blocked: Reason | None = None
        raw: tuple[float, float] | None = None
        infer_ns: int | None = None
        deadline_missed = False
        emit_at = now
        if status is FrameStatus.NONE:
            blocked = Reason.NO_FRAME
        elif status is FrameStatus.STALE:
            blocked = Reason.STALE_FRAME
            if stats.pilot_has_history:
                pilot.reset()
                stats.pilot_has_history = False
            stats.last_sequence = None
        else:
            assert frame is not None
            stats.frame_age.add(now - frame.capture_ns)
            if status is FrameStatus.REUSED:
                stats.reused_frames += 1
            elif status is FrameStatus.GAP:
                stats.sequence_gaps += 1
                if pilot.resets_on_gap:
                    pilot.reset()
            stats.last_sequence = frame.sequence
            emit_at = frame.capture_ns + config.latency_ns
            if status is FrameStatus.REUSED and emit_at < now:
                # The camera gave nothing new: keep the emit phase locked to its capture
                # time, whole periods later (a dropped frame is not a deadline miss).
                emit_at += -((emit_at - now) // config.period_ns) * config.period_ns
            try:
                pilot.push(frame)
                stats.pilot_has_history = True
                if config.start_policy == "pad":
                    pads = 0
                    while not pilot.ready and pads < PAD_PUSH_LIMIT:
                        pilot.push(frame)
                        pads += 1
            except Exception as error:  # a pilot must never take the loop down
                blocked = Reason.INFERENCE_ERROR
                stats.note_error(tick, "push", error)
                pilot.reset()
                stats.pilot_has_history = False
            if blocked is None:
                if not pilot.ready:
                    blocked = Reason.WARMUP
                elif not will_override:
                    infer_started = stopwatch()
                    try:
                        raw = pilot.infer()
                    except Exception as error:
                        blocked = Reason.INFERENCE_ERROR
                        stats.note_error(tick, "infer", error)
                    infer_ns = stopwatch() - infer_started
                    stats.inferences += 1
                    stats.infer.add(infer_ns)
                    if blocked is None and clock.now_ns() > emit_at:
                        deadline_missed = True
                        stats.deadline_misses += 1

        command, self.governor_state = govern(
            self.governor_state,
            GovernorInput(
                tick=tick,
                raw=raw,
                blocked=blocked,
                deadline_missed=deadline_missed,
                estop=estop,
                rearm=rearm,
                link_down=link_down,
            ),
            self.limits,
        )
        carries_output = command.reason in PILOT_REASONS
        before_wait = stopwatch()
        if carries_output:
            clock.sleep_until(emit_at)
        after_wait = stopwatch()
        self.bridge.send(command)
        emit_ns = clock.now_ns()
        if stats.first_emit_ns is None:
            stats.first_emit_ns = emit_ns
        if carries_output:
            stats.emit_lateness.add(emit_ns - emit_at)
        stats.count(command.reason)
        stats.ticks += 1
        sent = stopwatch()
        overhead_ns = (before_wait - work_started) + (sent - after_wait) - (infer_ns or 0)
        if self.telemetry is not None:
            record = TickRecord(
                tick=tick,
                deadline_ns=deadline,
                command=command,
                emit_ns=emit_ns,
                capture_ns=frame.capture_ns if frame is not None else None,
                frame_sequence=frame.sequence if frame is not None else None,
                frame_reused=status is FrameStatus.REUSED,
                infer_ms=None if infer_ns is None else infer_ns / 1e6,
                overhead_ms=overhead_ns / 1e6,
                deadline_miss=deadline_missed,
                skipped_before=skipped_before,
                raw_steering=None if raw is None else raw[0],
                raw_throttle=None if raw is None else raw[1],
            )
            self.telemetry.record(record, frame)
            telemetry_ns = stopwatch() - sent
            stats.telemetry.add(telemetry_ns)
            overhead_ns += telemetry_ns
        stats.overhead.add(overhead_ns)

    def _shutdown(self, tick: int, stats: _RunStats) -> None:
        """Neutral with reason SHUTDOWN, sent and recorded, whatever ended the run."""
        command, self.governor_state = govern(
            self.governor_state, GovernorInput(tick=tick, shutdown=True), self.limits
        )
        if not self.bridge.is_open:
            return
        now = self.clock.now_ns()
        self.bridge.send(command)
        emit_ns = self.clock.now_ns()
        stats.count(command.reason)
        if stats.first_emit_ns is None:
            stats.first_emit_ns = emit_ns
        if self.telemetry is not None:
            self.telemetry.record(
                TickRecord(tick=tick, deadline_ns=now, command=command, emit_ns=emit_ns), None
            )


class _RunStats:
    """Counters and samples of one run (mutable, private to the loop)."""

    def __init__(self) -> None:
        self.ticks = 0
        self.inferences = 0
        self.skipped = 0
        self.deadline_misses = 0
        self.reused_frames = 0
        self.sequence_gaps = 0
        self.reasons: dict[Reason, int] = {}
        self.infer = _Samples()
        self.overhead = _Samples()
        self.telemetry = _Samples()
        self.emit_lateness = _Samples()
        self.wake_lateness = _Samples()
        self.frame_age = _Samples()
        self.first_emit_ns: int | None = None
        self.last_sequence: int | None = None
        self.pilot_has_history = False
        self.errors: list[str] = []

    def count(self, reason: Reason) -> None:
        self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def note_error(self, tick: int, stage: str, error: BaseException) -> None:
        if len(self.errors) < ERRORS_KEPT:
            self.errors.append(f"tick {tick}: {stage}: {type(error).__name__}: {error}")

    def summary(self, config: LoopConfig, duration_ns: int) -> LoopSummary:
        return LoopSummary(
            ticks=self.ticks,
            inferences=self.inferences,
            skipped_ticks=self.skipped,
            deadline_misses=self.deadline_misses,
            reused_frames=self.reused_frames,
            sequence_gaps=self.sequence_gaps,
            infer_ms=Percentiles.of(self.infer.values(), 1e6),
            overhead_ms=Percentiles.of(self.overhead.values(), 1e6),
            telemetry_ms=Percentiles.of(self.telemetry.values(), 1e6),
            emit_lateness_us=Percentiles.of(self.emit_lateness.values(), 1e3),
            wake_lateness_us=Percentiles.of(self.wake_lateness.values(), 1e3),
            frame_age_ms=Percentiles.of(self.frame_age.values(), 1e6),
            reasons={reason.value: count for reason, count in self.reasons.items()},
            duration_s=duration_ns / 1e9,
            rate_hz=config.rate_hz,
            first_emit_ns=self.first_emit_ns,
            errors=tuple(self.errors),
        )


# --- process set-up for the car ------------------------------------------------------------
def apply_scheduling(config: LoopConfig) -> dict[str, str]:
    """Real-time priority and CPU pinning where the OS allows; where it does not, skip it
    and say why (the summary reports it)."""
    report: dict[str, str] = {}
    if config.realtime_priority:
        if not hasattr(os, "sched_setscheduler"):
            report["realtime_priority"] = "skipped: not supported on this OS"
        else:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.realtime_priority))
                report["realtime_priority"] = f"SCHED_FIFO {config.realtime_priority}"
            except OSError as error:
                report["realtime_priority"] = f"skipped: {error.strerror}"
    if config.cpu_affinity:
        if not hasattr(os, "sched_setaffinity"):
            report["cpu_affinity"] = "skipped: not supported on this OS"
        else:
            try:
                os.sched_setaffinity(0, set(config.cpu_affinity))
                report["cpu_affinity"] = ",".join(str(c) for c in sorted(config.cpu_affinity))
            except OSError as error:
                report["cpu_affinity"] = f"skipped: {error.strerror}"
    return report


def install_signal_handlers(loop: ControlLoop) -> Callable[[], None]:
    """SIGINT/SIGTERM -> stop (neutral, SHUTDOWN); SIGUSR1 -> e-stop; SIGUSR2 -> re-arm.
    Returns a function that restores the previous handlers. Main thread only."""
    handlers: dict[int, Callable[[], None]] = {
        signal.SIGINT: loop.request_stop,
        signal.SIGTERM: loop.request_stop,
    }
    if hasattr(signal, "SIGUSR1"):
        handlers[signal.SIGUSR1] = loop.request_estop
        handlers[signal.SIGUSR2] = loop.request_rearm
    previous = {}
    for number, action in handlers.items():
        previous[number] = signal.signal(number, lambda _signum, _frame, act=action: act())

    def restore() -> None:
        for number, handler in previous.items():
            signal.signal(number, handler)

    return restore
