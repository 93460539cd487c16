"""Moving the simulated world along a clock: physics, camera captures, pulses.

`SimRunner` is the one place the simulation advances. Everything that happens in the
simulated car happens inside `advance_to(t)`:

- physics (`World.advance_to`) in integration steps, with the pulse widths on the servo and
  ESC lines sampled at the start of each step from a `pulse_source` (the firmware emulator's
  PWM pins, the CAN node's outputs, or the direct bridge), optionally through a delay line
  (`actuation_delay_ns`: the pulses reach the servo and ESC that much later — added
  latency that the control loop itself cannot see or compensate);
- camera captures every `camera_period_ns`: the car's pose is recorded at the capture
  instant and rendered when a frame is asked for (`latest_frame`), so a frame is exactly
  what the camera saw at its capture time whenever it is rendered;
- `observers`, called after every advance, for whoever watches (the harness's run
  script: stop conditions and the scripted push).

Two clocks drive it:

- `SimClock` (lockstep): `now_ns()` is the simulated time and `sleep_until(t)` advances the
  world to t. The control loop runs unchanged; the simulation only moves while the loop
  waits, so inference costs no simulated time and runs are deterministic.
- `RealTimeSimClock`: time is the wall clock (monotonic, from the clock's creation); the
  world catches up with it whenever the clock is read, and is computed ahead to the
  deadline while the loop sleeps. Inference takes real time during which the car keeps
  going with the old pulses, so latency delays actuation as it does on the car.

Time domains: world time starts at 0; `origin_ns` is the clock-domain time of world time 0,
so frames carry `capture_ns` in the loop clock's domain.
"""

from __future__ import annotations

import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from mac_runtime.messages import RgbdFrame
from sim_harness.world import World

NS_PER_S = 1_000_000_000
CAMERA_RATE_HZ = 20.0  # the paper's camera: RGB-D at 20 FPS
Pulses = tuple[float | None, float | None]
PulseSource = Callable[[], Pulses]
_NO_PULSE: Pulses = (None, None)  # idle lines: servo holds, ESC neutral (actuators.py)


class WorldClock:
    """A read-only clock at the world's current time (in the loop clock's domain). Given to
    the firmware and CAN node emulators, which read the time inside an integration step;
    it never advances anything itself."""

    def __init__(self, world: World, origin_ns: int = 0) -> None:
        self.world = world
        self.origin_ns = origin_ns

    def now_ns(self) -> int:
        return self.origin_ns + self.world.time_ns

    def sleep_until(self, deadline_ns: int) -> None:
        raise RuntimeError("the world clock is read-only; advance the SimRunner instead")


@dataclass(frozen=True)
class _Capture:
    sequence: int
    time_ns: int  # world time
    x: float
    y: float
    yaw: float


class SimRunner:
    """Advances one World; see the module docstring."""

    def __init__(
        self,
        world: World,
        pulse_source: PulseSource | None = None,
        *,
        origin_ns: int = 0,
        camera_period_ns: int = round(NS_PER_S / CAMERA_RATE_HZ),
        camera_phase_ns: int = 0,
        actuation_delay_ns: int = 0,
        camera_lead_ns: int | None = None,
    ) -> None:
        if camera_period_ns <= 0 or actuation_delay_ns < 0 or camera_phase_ns < 0:
            raise ValueError("camera period must be > 0; delay and phase >= 0")
        self.world = world
        self.pulse_source: PulseSource = pulse_source or (lambda: _NO_PULSE)
        self.origin_ns = origin_ns
        self.camera_period_ns = camera_period_ns
        self.actuation_delay_ns = actuation_delay_ns
        self.world_clock = WorldClock(world, origin_ns)
        self._next_capture_ns = world.time_ns + camera_phase_ns
        # Free-running camera started by the first request (real time): captures then fall
        # `camera_lead_ns` before each of the loop's ticks, as a camera whose frames are
        # ready just before the loop wakes. None: captures from world time 0 + phase.
        self._camera_lead_ns = camera_lead_ns
        if camera_lead_ns is not None:
            if not 0 <= camera_lead_ns < camera_period_ns:
                raise ValueError("camera lead must lie in [0, camera period)")
            self._next_capture_ns = None
        self._capture: _Capture | None = None
        self._frame: RgbdFrame | None = None  # rendered newest capture
        self._captures = 0
        self._history: deque[tuple[int, Pulses]] = deque([(-1, _NO_PULSE)])
        self.observers: list[Callable[[SimRunner], None]] = []
        self.pulses_applied: Pulses = _NO_PULSE  # what the servo/ESC lines carry now

    # --- time ----------------------------------------------------------------------------
    @property
    def now_ns(self) -> int:
        """Current time in the loop clock's domain."""
        return self.origin_ns + self.world.time_ns

    def advance_to(self, t_ns: int) -> None:
        """Advance the world to clock-domain time t_ns (no-op if it is there already)."""
        target = t_ns - self.origin_ns
        world = self.world
        while True:
            capture_ns = self._next_capture_ns
            if capture_ns is not None and world.time_ns >= capture_ns:
                self._take_capture()
                capture_ns = self._next_capture_ns
            if world.time_ns >= target:
                break
            stop = target if capture_ns is None else min(target, capture_ns)
            world.advance_to(stop, self._pulses_at)
        for observer in self.observers:
            observer(self)

    def _pulses_at(self, world_ns: int) -> Pulses:
        current = self.pulse_source()
        delay = self.actuation_delay_ns
        if delay == 0:
            self.pulses_applied = current
            return current
        history = self._history
        if history[-1][1] != current:
            history.append((world_ns, current))
        due = world_ns - delay
        while len(history) > 1 and history[1][0] <= due:
            history.popleft()
        self.pulses_applied = history[0][1]
        return history[0][1]

    # --- camera --------------------------------------------------------------------------
    def _take_capture(self) -> None:
        state = self.world.state
        self._capture = _Capture(self._captures, self.world.time_ns, state.x, state.y, state.yaw)
        self._captures += 1
        self._frame = None
        assert self._next_capture_ns is not None
        self._next_capture_ns += self.camera_period_ns

    def latest_frame(self) -> RgbdFrame | None:
        """The newest capture, rendered (once) as the camera saw it; None before the first."""
        if self._next_capture_ns is None:
            assert self._camera_lead_ns is not None
            self._next_capture_ns = (
                self.world.time_ns + self.camera_period_ns - self._camera_lead_ns
            )
        capture = self._capture
        if capture is None:
            return None
        if self._frame is None:
            rgb, depth = self.world.camera.render(
                capture.x, capture.y, capture.yaw, capture.sequence
            )
            self._frame = RgbdFrame(
                sequence=capture.sequence,
                capture_ns=self.origin_ns + capture.time_ns,
                rgb=rgb,
                depth=depth,
            )
        return self._frame

    def warm_up_camera(self) -> None:
        """Build the camera (it rasterises the track map, ~0.5 s) and render one throwaway
        view, so the first real frame costs what every other frame does."""
        state = self.world.state
        self.world.camera.render(state.x, state.y, state.yaw, 0)

    @property
    def frame_size(self) -> tuple[int, int]:
        config = self.world.camera_config
        return config.height, config.width

    @property
    def frames_captured(self) -> int:
        return self._captures


class SimClock:
    """Lockstep: the simulated time is the clock; sleeping advances the world."""

    def __init__(self, runner: SimRunner) -> None:
        self.runner = runner

    def now_ns(self) -> int:
        return self.runner.now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        self.runner.advance_to(deadline_ns)

    def sync(self) -> None:
        """Nothing to catch up with: lockstep time only moves in sleep_until."""


class RealTimeSimClock:
    """Real time: the wall clock (monotonic, 0 at creation) is the clock.

    Reading the time catches the world up with the wall clock, so whatever the loop spent
    computing (inference above all) the car spent driving on the old pulses. Sleeping
    computes the world up to the deadline first (nothing can change the pulses while the
    loop sleeps, and nothing is observed before it wakes), renders the newest frame, then
    waits on the wall clock — a coarse sleep and a short spin, like `WallClock`.
    """

    def __init__(self, runner: SimRunner, spin_ns: int = 1_000_000) -> None:
        if spin_ns < 0:
            raise ValueError("spin_ns must be >= 0")
        self.runner = runner
        self.spin_ns = spin_ns
        self._start_ns = time.monotonic_ns() - runner.now_ns
        # Sleeps whose simulation work (physics and rendering up to the deadline) ended
        # after the deadline: the simulator, not the runtime, made the loop late.
        self.overruns = 0
        self.overrun_max_ns = 0

    def _wall_ns(self) -> int:
        return time.monotonic_ns() - self._start_ns

    def sync(self) -> int:
        """Catch the world up with the wall clock; returns the wall clock's time."""
        now = self._wall_ns()
        self.runner.advance_to(now)
        return now

    def now_ns(self) -> int:
        return self.sync()

    def sleep_until(self, deadline_ns: int) -> None:
        self.sync()
        self.runner.advance_to(deadline_ns)
        self.runner.latest_frame()  # render now, not when the loop asks for the frame
        wall_deadline = deadline_ns + self._start_ns
        overrun = time.monotonic_ns() - wall_deadline
        if overrun > 0:
            self.overruns += 1
            self.overrun_max_ns = max(self.overrun_max_ns, overrun)
        remaining = wall_deadline - time.monotonic_ns() - self.spin_ns
        if remaining > 0:
            time.sleep(remaining / 1e9)
        while time.monotonic_ns() < wall_deadline:
            pass


# Worlds opened by `sim:TRACK` sources, so a `sim://TRACK` bridge opened separately (mac-run
# builds source and bridge from two URLs) drives the same car. Weak: a closed, dropped
# source leaves nothing behind.
_OPEN_RUNNERS: weakref.WeakValueDictionary[str, SimRunner] = weakref.WeakValueDictionary()


def _key(name: str) -> str:
    # `sim://` URLs carry a track path without its leading slash (sim:///a/b.json)
    return name.strip("/")


def register_runner(name: str, runner: SimRunner) -> None:
    _OPEN_RUNNERS[_key(name)] = runner


def unregister_runner(name: str, runner: SimRunner) -> None:
    if _OPEN_RUNNERS.get(_key(name)) is runner:
        del _OPEN_RUNNERS[_key(name)]


def find_runner(name: str) -> SimRunner | None:
    """The open runner registered under `name`; with an empty name, the only one open."""
    if _key(name):
        return _OPEN_RUNNERS.get(_key(name))
    runners = list(_OPEN_RUNNERS.values())
    return runners[0] if len(runners) == 1 else None
