"""The fixed-latency control loop: one tick every 1/rate_hz on absolute deadlines.

(Longer than our ~500-line rule on purpose: the seven steps of a tick are methods of one
class so they read in order; the loop's settings and pure policies live in
`mac_runtime.loop_policy`, its statistics in `mac_runtime.loop_stats`, process scheduling in
`mac_runtime.scheduling`.)

One tick (docs/runtime.md, "One tick"):

1. wait for the tick's deadline `start + k * period` (absolute, so no drift);
2. read the bridge's health (its e-stop flag latches the governor), poll the controllers
   (`mac_runtime.drive_control`: drive mode, events, the human's sticks) and read the
   source's newest frame;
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
5. infer (only in the modes that need the pilot: `local_angle`, `local`), merge the
   pilot's and the human's outputs by drive mode (`mac_runtime.drive_mode.merge_drive`) and
   hand the result to the safety governor (`mac_runtime.governor.govern`, pure); in `user`
   mode the frame policy still applies (a dead camera stops the car) unless
   `user_ignores_stale`, and the human's command goes out at once;
6. a command carrying the pilot's output is emitted at the frame's capture time + the fixed
   latency (`latency_ms`); overrides (neutral) go out at once; inference that finishes after
   that emit time is a deadline miss (the governor holds, then neutralises);
7. write the tick record (telemetry; the recording tub while recording is on; both off
   the control thread), publish the loop's state to the controllers, then pick the next
   deadline: a tick whose deadline has already passed is skipped and counted, never run
   late in a burst. A tub that can no longer be written stops the run (`TubWriteFailed`)
   after neutral.

Time: every wait and every timestamp goes through the injected `Clock` (`now_ns`,
`sleep_until`), so the same loop runs on the car's wall clock and in lockstep with a
simulator whose clock advances the world inside `sleep_until`. Durations of computation for
the statistics (`infer_ms`, `overhead_ms`) come from a separate `stopwatch` (process
performance counter by default); it decides nothing, so lockstep runs stay deterministic and
still report what the computation really cost.

Statistics (`mac_runtime.loop_stats`) only record what happened; the state the loop decides
with (the last frame's sequence number, whether the pilot holds a history) lives in the
loop. Real-time priority and CPU pinning are process set-up (`mac_runtime.scheduling`).

Ownership: whoever builds the loop creates the source and the bridge. `run()` opens them if
they are not open yet (the source first, then checks the pilot against it, and only then
the bridge, so a start-up error moves nothing), and ends by sending neutral with reason
SHUTDOWN. Closing them (the bridge's close sends neutral once more) is the caller's job.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass

from mac_runtime.bridge import MotorBridge
from mac_runtime.clock import Clock
from mac_runtime.controller import DriveMode
from mac_runtime.drive_control import DriveControl, HumanTick
from mac_runtime.drive_mode import merge_drive
from mac_runtime.governor import GovernorInput, GovernorState, SafetyLimits, govern
from mac_runtime.loop_policy import (
    CPU_SETSIZE,
    MIN_LATENCY_MS,
    START_POLICIES,
    FrameStatus,
    LoopConfig,
    check_compatible,
    classify_frame,
    next_tick_after,
)
from mac_runtime.loop_stats import LoopSummary, RunStats
from mac_runtime.messages import BridgeHealth, Command, Reason, RgbdFrame
from mac_runtime.pilot import Pilot
from mac_runtime.sources import FrameSource
from mac_runtime.telemetry import RecordingTub, Telemetry, TickRecord
from mac_runtime.tub_writer import TubWriteFailed

PAD_PUSH_LIMIT = 10_000  # a pilot that is still not ready after this many pads never will be
# Reasons whose command carries the pilot's output: emitted at capture + latency.
PILOT_REASONS = frozenset({Reason.OK, Reason.CLAMPED, Reason.SLEW})


# --- the loop -------------------------------------------------------------------------------
@dataclass(frozen=True)
class _LinkState:
    """Step 2: what the bridge's health and the e-stop/re-arm requests say this tick."""

    estop: bool
    rearm: bool
    link_down: bool
    health: BridgeHealth | None = None

    def overrides(self, governor_state: GovernorState) -> bool:
        """True when the governor will send neutral whatever the pilot says."""
        return self.estop or self.link_down or (governor_state.estop_latched and not self.rearm)


@dataclass
class _PilotStep:
    """Steps 3-5 of one tick: why the pilot cannot drive (None: it can), its raw output and
    when a command carrying it is due."""

    emit_at: int
    blocked: Reason | None = None
    raw: tuple[float, float] | None = None
    infer_ns: int | None = None
    deadline_missed: bool = False


class ControlLoop:
    def __init__(
        self,
        config: LoopConfig,
        pilot: Pilot | None,
        source: FrameSource,
        bridge: MotorBridge,
        clock: Clock,
        limits: SafetyLimits,
        telemetry: Telemetry | None = None,
        stopwatch: Callable[[], int] = time.perf_counter_ns,
        drive: DriveControl | None = None,
        recording: RecordingTub | None = None,
    ) -> None:
        """`pilot` None: only `user` mode (then `drive` must have a controller). `drive`
        None: no controllers, the pilot drives alone (`local`). `recording`: the training
        tub, written while a controller has recording on."""
        self.config = config
        self.pilot = pilot
        self.drive = drive if drive is not None else DriveControl((), None, pilot is not None)
        if pilot is None and self.drive.pilot_available:
            raise ValueError("no pilot: give the DriveControl pilot_available=False")
        self.recording = recording
        self.source = source
        self.bridge = bridge
        self.clock = clock
        self.limits = limits
        self.telemetry = telemetry
        # Both tubs share one writer (its drop counters go into every record): found once.
        self._writer = next(
            (
                tub.writer
                for tub in (telemetry, recording)
                if tub is not None and tub.writer is not None
            ),
            None,
        )
        self.stopwatch = stopwatch
        self.governor_state = GovernorState()
        # The loop's own control state, reset at the start of every run.
        self._last_sequence: int | None = None  # of the last frame pushed to the pilot
        self._pilot_has_history = False  # frames were pushed since the pilot's last reset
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
        """Open the source, check the pilot against it, open the controllers, then the
        bridge (last: nothing reaches the motors before everything else is ready). A
        source with a thread of its own preprocesses for the pilot there."""
        if self.pilot is not None and self.pilot.preparer is not None:
            self.source.set_preparer(self.pilot.preparer)
        self.source.open()
        if self.pilot is not None:
            check_compatible(self.pilot, self.source)
        self.drive.open()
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
        stats = RunStats()
        self._last_sequence = None
        self._pilot_has_history = False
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
        return stats.summary(config.rate_hz, clock.now_ns() - start_ns)

    def _tick(self, tick: int, deadline: int, skipped_before: int, stats: RunStats) -> None:
        """One tick, after run() waited for its deadline (step 1); the steps are those of
        the module docstring."""
        now = self.clock.now_ns()
        work_started = self.stopwatch()
        stats.wake_lateness.add(now - deadline)
        # 2. the bridge's health, the controllers, the source's newest frame
        link = self._read_link()
        human = self.drive.step(now, self.governor_state.estop_latched)
        link = self._apply_human(human, link)
        frame = self.source.latest()
        # 3. the frame policy
        status = classify_frame(frame, now, self._last_sequence, self.config.stale_ns)
        if human.mode.needs_pilot:
            step = self._apply_frame_policy(status, frame, now, stats)
            if frame is not None and step.blocked is None:
                # 4. the start-up policy, while pushing the frame; 5. inference
                self._push(tick, frame, step, stats)
                if step.blocked is None:
                    overridden = link.overrides(self.governor_state) or (
                        human.mode is DriveMode.LOCAL_ANGLE and human.human.throttle_lost
                    )
                    self._infer(tick, step, overridden, stats)
        else:
            step = self._frame_policy_by_hand(status, frame, now, stats)
        # 5. the mode merge and the safety governor
        command = self._govern(tick, step, link, human)
        # 6. the command goes out (at capture + latency when it carries the pilot's output)
        waited_ns, emit_ns = self._emit(command, step.emit_at, stats)
        sent = self.stopwatch()
        overhead_ns = (sent - work_started) - waited_ns - (step.infer_ns or 0)
        # 7. the tick record (run() then picks the next deadline)
        self._record(
            tick,
            deadline,
            skipped_before,
            command,
            emit_ns,
            frame,
            status,
            step,
            overhead_ns,
            sent,
            stats,
            human,
        )
        self._publish(tick, now, command, step, link, human, frame, stats)

    def _read_link(self) -> _LinkState:
        """Step 2: the bridge's e-stop latches like a requested one; a re-arm counts only
        while the bridge no longer reports an e-stop. Requests are consumed."""
        health = self.bridge.health()
        link = _LinkState(
            estop=health.estop or self._estop_requested,
            rearm=self._rearm_requested and not health.estop,
            link_down=not health.connected,
            health=health,
        )
        self._estop_requested = False
        self._rearm_requested = False
        return link

    def _apply_human(self, human: HumanTick, link: _LinkState) -> _LinkState:
        """Step 2: a controller's e-stop latches like SIGUSR1, its re-arm counts like
        SIGUSR2; its recording start and erase reach the recording tub."""
        if self.recording is not None:
            if human.recording_started:
                self.recording.start()
            if human.erase:
                self.recording.erase(human.erase)
        if not (human.estop or human.rearm):
            return link
        board_estop = link.health is not None and link.health.estop
        return _LinkState(
            estop=link.estop or human.estop,
            rearm=(link.rearm or human.rearm) and not board_estop,
            link_down=link.link_down,
            health=link.health,
        )

    def _frame_policy_by_hand(
        self, status: FrameStatus, frame: RgbdFrame | None, now: int, stats: RunStats
    ) -> _PilotStep:
        """Step 3 in `user` mode: the pilot does not run (and forgets its history, which
        would have a hole when it drives again); no frame or a stale one still stops the
        car unless `user_ignores_stale`. The human's command goes out at once."""
        if self._pilot_has_history and self.pilot is not None:
            self.pilot.reset()
            self._pilot_has_history = False
        self._last_sequence = None
        blocked = None
        if status is FrameStatus.NONE:
            blocked = Reason.NO_FRAME
        elif status is FrameStatus.STALE:
            blocked = Reason.STALE_FRAME
        elif frame is not None:
            stats.frame_age.add(now - frame.capture_ns)
        if self.drive.settings.user_ignores_stale:
            blocked = None
        return _PilotStep(emit_at=now, blocked=blocked)

    def _apply_frame_policy(
        self, status: FrameStatus, frame: RgbdFrame | None, now: int, stats: RunStats
    ) -> _PilotStep:
        """Step 3: block the pilot on no frame or a stale one (which also resets it), count
        reused frames and gaps, and fix when a command from this frame is due."""
        if status is FrameStatus.NONE:
            return _PilotStep(emit_at=now, blocked=Reason.NO_FRAME)
        if status is FrameStatus.STALE:
            if self._pilot_has_history:
                self.pilot.reset()
                self._pilot_has_history = False
            self._last_sequence = None
            return _PilotStep(emit_at=now, blocked=Reason.STALE_FRAME)
        assert frame is not None
        config = self.config
        stats.frame_age.add(now - frame.capture_ns)
        if status is FrameStatus.REUSED:
            stats.reused_frames += 1
        elif status is FrameStatus.GAP:
            stats.sequence_gaps += 1
            if self.pilot.resets_on_gap:
                self.pilot.reset()
        self._last_sequence = frame.sequence
        emit_at = frame.capture_ns + config.latency_ns
        if status is FrameStatus.REUSED and emit_at < now:
            # The camera gave nothing new: keep the emit phase locked to its capture
            # time, whole periods later (a dropped frame is not a deadline miss).
            emit_at += -((emit_at - now) // config.period_ns) * config.period_ns
        return _PilotStep(emit_at=emit_at)

    def _push(self, tick: int, frame: RgbdFrame, step: _PilotStep, stats: RunStats) -> None:
        """Step 4: push the frame (with `pad`, until the pilot is ready); a pilot that
        raises is reset and blocked, never allowed to take the loop down."""
        pilot = self.pilot
        try:
            pilot.push(frame)
            self._pilot_has_history = True
            if self.config.start_policy == "pad":
                pads = 0
                while not pilot.ready and pads < PAD_PUSH_LIMIT:
                    pilot.push(frame)
                    pads += 1
        except Exception as error:
            step.blocked = Reason.INFERENCE_ERROR
            stats.note_error(tick, "push", error)
            pilot.reset()
            self._pilot_has_history = False

    def _infer(self, tick: int, step: _PilotStep, overridden: bool, stats: RunStats) -> None:
        """Step 5: infer unless the pilot is still warming up or the governor will override
        it anyway; finishing after the emit time is a deadline miss."""
        if not self.pilot.ready:
            step.blocked = Reason.WARMUP
            return
        if overridden:
            return
        infer_started = self.stopwatch()
        try:
            step.raw = self.pilot.infer()
        except Exception as error:
            step.blocked = Reason.INFERENCE_ERROR
            stats.note_error(tick, "infer", error)
        step.infer_ns = self.stopwatch() - infer_started
        stats.inferences += 1
        stats.infer.add(step.infer_ns)
        if step.blocked is None and self.clock.now_ns() > step.emit_at:
            step.deadline_missed = True
            stats.deadline_misses += 1

    def _govern(self, tick: int, step: _PilotStep, link: _LinkState, human: HumanTick) -> Command:
        """Step 5: the mode merge, then the safety governor decides the command (both pure;
        the governor's state is kept)."""
        target = merge_drive(
            human.mode, human.human, step.raw, self.drive.settings.ai_throttle_mult
        )
        command, self.governor_state = govern(
            self.governor_state,
            GovernorInput(
                tick=tick,
                raw=target.raw,
                blocked=step.blocked,
                deadline_missed=step.deadline_missed,
                estop=link.estop,
                rearm=link.rearm,
                link_down=link.link_down,
                controller_lost=target.controller_lost,
            ),
            self.limits,
        )
        return command

    def _emit(self, command: Command, emit_at: int, stats: RunStats) -> tuple[int, int]:
        """Step 6: wait for `emit_at` if the command carries the pilot's output, send it.
        Returns (stopwatch time spent waiting, loop clock time it was sent)."""
        carries_output = command.reason in PILOT_REASONS
        before_wait = self.stopwatch()
        if carries_output:
            self.clock.sleep_until(emit_at)
        after_wait = self.stopwatch()
        self.bridge.send(command)
        emit_ns = self.clock.now_ns()
        if stats.first_emit_ns is None:
            stats.first_emit_ns = emit_ns
        if carries_output:
            stats.emit_lateness.add(emit_ns - emit_at)
        stats.count(command.reason)
        stats.ticks += 1
        return after_wait - before_wait, emit_ns

    def _record(
        self,
        tick: int,
        deadline: int,
        skipped_before: int,
        command: Command,
        emit_ns: int,
        frame: RgbdFrame | None,
        status: FrameStatus,
        step: _PilotStep,
        overhead_ns: int,
        sent: int,
        stats: RunStats,
        human: HumanTick,
    ) -> None:
        """Step 7: the tick record to telemetry and, while recording, to the recording tub;
        queueing them counts as loop overhead. A tub that failed stops the run."""
        recording = self.recording if human.state.recording else None
        if self.telemetry is not None or recording is not None:
            raw = step.raw
            writer = self._writer
            record = TickRecord(
                tick=tick,
                deadline_ns=deadline,
                command=command,
                emit_ns=emit_ns,
                capture_ns=frame.capture_ns if frame is not None else None,
                frame_sequence=frame.sequence if frame is not None else None,
                frame_reused=status is FrameStatus.REUSED,
                infer_ms=None if step.infer_ns is None else step.infer_ns / 1e6,
                overhead_ms=overhead_ns / 1e6,
                deadline_miss=step.deadline_missed,
                skipped_before=skipped_before,
                raw_steering=None if raw is None else raw[0],
                raw_throttle=None if raw is None else raw[1],
                mode=human.mode.value,
                user_steering=human.human.steering,
                user_throttle=human.human.throttle,
                dropped_frames=0 if writer is None else writer.dropped_frames,
                dropped_records=0 if writer is None else writer.dropped_records,
            )
            if self.telemetry is not None:
                self.telemetry.record(record, frame)
            if recording is not None:
                recording.record(record, frame)
            telemetry_ns = self.stopwatch() - sent
            stats.telemetry.add(telemetry_ns)
            overhead_ns += telemetry_ns
        stats.overhead.add(overhead_ns)
        failure = self._tub_failure()
        if failure is not None:
            if self.recording is not None:
                self.drive.stop_recording()
            raise TubWriteFailed(failure)

    def _tub_failure(self) -> str | None:
        for target in (self.telemetry, self.recording):
            if target is not None and target.failure is not None:
                return target.failure
        return None

    def _publish(
        self,
        tick: int,
        now: int,
        command: Command,
        step: _PilotStep,
        link: _LinkState,
        human: HumanTick,
        frame: RgbdFrame | None,
        stats: RunStats,
    ) -> None:
        """Step 7: the loop's state and newest frame to the controllers (O(1) each)."""
        self.drive.publish_tick(
            tick=tick,
            now_ns=now,
            command=command,
            human=human,
            frame=frame,
            infer_ms=None if step.infer_ns is None else step.infer_ns / 1e6,
            deadline_misses=stats.deadline_misses,
            health=link.health,
            estop_latched=self.governor_state.estop_latched,
            records=0 if self.recording is None else self.recording.records,
        )

    def _shutdown(self, tick: int, stats: RunStats) -> None:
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
                TickRecord(
                    tick=tick,
                    deadline_ns=now,
                    command=command,
                    emit_ns=emit_ns,
                    mode=self.drive.state.mode.value,
                ),
                None,
            )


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


# Re-exported: callers import the loop's settings and policies from here.
__all__ = [
    "CPU_SETSIZE",
    "MIN_LATENCY_MS",
    "PILOT_REASONS",
    "START_POLICIES",
    "ControlLoop",
    "FrameStatus",
    "LoopConfig",
    "LoopSummary",
    "check_compatible",
    "classify_frame",
    "install_signal_handlers",
    "next_tick_after",
]
