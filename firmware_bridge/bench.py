"""`mac-bench`: calibrate, sweep, ping and watch a motor bridge; run a firmware emulator.

    mac-bench calibrate --bridge URL [--out calibration.toml]
    mac-bench sweep     --bridge URL --channel steering|throttle [--calibration FILE]
    mac-bench ping      --bridge URL [-n N]
    mac-bench status    --bridge URL
    mac-bench emulate   --pty | --can URL

Every bridge command takes `--emulate`: for `can://` URLs it runs the node emulator of the
URL's profile in this process (python-can's virtual bus lives inside one process), on the
same interface and channel, so `can://virtual/bench` works without hardware.

Calibration drives raw pulse widths through the ordinary bridge interface: the bridge is
opened with a *bench calibration* whose end points span the whole pulse range the link
accepts, and each wanted pulse is turned into the command value that this calibration maps
back to exactly that pulse (`value_from_pulse`, then `pulse_us` in the bridge).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Protocol

import numpy as np

from firmware_bridge.bridge import MotorBridge, open_bridge
from firmware_bridge.calibration import (
    PULSE_MAX_US,
    PULSE_MIN_US,
    Calibration,
    CalibrationError,
    ChannelCalibration,
    load_calibration,
    save_calibration,
    value_from_pulse,
)
from mac_runtime.clock import Clock, WallClock
from mac_runtime.errors import UsageErrorParser, UserError, cli_errors
from mac_runtime.messages import Command, Reason

NS_PER_S = 1_000_000_000
CHANNELS = ("steering", "throttle")
MARK_NAMES = {
    "steering": {"low": "left", "centre": "centre", "high": "right"},
    "throttle": {"low": "reverse", "centre": "neutral", "high": "forward"},
}
HELP = """keys:
  s / t        choose the steering / throttle channel
  , / .        nudge down / up by the small step   (terminal: left / right arrow)
  < / >        nudge down / up by the large step   (terminal: down / up arrow)
  digits Enter jump to that pulse width in us (throttle moves at most one capped step)
  l / c / h    mark the pulse as the low end (steering left, throttle reverse),
               the centre (steering centre, throttle neutral) or the high end (right, forward)
  n            back to this channel's centre / neutral
  a            ESC arming sequence: hold the throttle at neutral (needed before throttle moves)
  p            show the marks
  w            write the calibration file (then y to confirm)
  q, Ctrl-C    quit; the outputs go back to neutral
  ?            this help"""


# --- key input ------------------------------------------------------------------------


class KeySource(Protocol):
    ended: bool

    def read(self, timeout_s: float) -> str | None:
        """The next key, or None when none came within `timeout_s` (or input ended)."""


class LineKeys:
    """Keys from piped input: every character of a line is a key, the newline is Enter."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream
        self.ended = False
        self._pending: list[str] = []
        try:
            self._fd: int | None = stream.fileno()
        except (OSError, AttributeError, ValueError):
            self._fd = None  # an in-memory stream: never blocks

    def read(self, timeout_s: float) -> str | None:
        if not self._pending and not self.ended:
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
                if not ready:
                    return None
            line = self.stream.readline()
            if not line:
                self.ended = True
            else:
                self._pending = list(line.rstrip("\r\n")) + ["\n"]
        return self._pending.pop(0) if self._pending else None


_ARROWS = {"[C": ".", "[D": ",", "[A": ">", "[B": "<"}


class TerminalKeys:
    """Single keys from a terminal in cbreak mode (no Enter needed; Ctrl-C still works)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.ended = False

    def read(self, timeout_s: float) -> str | None:
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout_s))
        if not ready:
            return None
        data = os.read(self.fd, 1)
        if not data:
            self.ended = True
            return None
        key = data.decode(errors="replace")
        if key == "\x1b":  # an arrow key is ESC [ X; a lone ESC quits
            ready, _, _ = select.select([self.fd], [], [], 0.02)
            if not ready:
                return "q"
            rest = os.read(self.fd, 2).decode(errors="replace")
            return _ARROWS.get(rest)
        if key == "\r":
            return "\n"
        if key == "\x03":
            raise KeyboardInterrupt
        return key


@contextlib.contextmanager
def terminal_keys(stream: IO[str]) -> Iterator[KeySource]:
    """TerminalKeys when `stream` is a terminal (restored afterwards), else LineKeys."""
    if not stream.isatty():
        yield LineKeys(stream)
        return
    import termios
    import tty

    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)  # TCSAFLUSH: keys typed before the tool was ready are dropped
        yield TerminalKeys(fd)
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


# --- the calibration session ----------------------------------------------------------


@dataclass(frozen=True)
class CalibrateOptions:
    small_step_us: int = 5
    large_step_us: int = 50
    throttle_step_cap_us: int = 25  # the most one key press moves the throttle
    idle_timeout_s: float = 15.0  # no key for this long: back to neutral
    arm_seconds: float = 3.0  # neutral hold of the ESC arming sequence
    rate_hz: float = 20.0  # pulses are re-sent at this rate (the node watchdog needs them)
    pulse_range_us: tuple[int, int] = (PULSE_MIN_US, PULSE_MAX_US)
    channels: tuple[str, ...] = CHANNELS  # channels this link can calibrate


@dataclass
class CalibrationSession:
    """What the user has done so far; `handle_key` is the whole key logic (no I/O)."""

    start: Calibration
    options: CalibrateOptions
    channel: str = "steering"
    pulses: dict[str, int] = field(default_factory=dict)
    marks: dict[str, dict[str, int]] = field(default_factory=dict)
    esc_armed: bool = False
    digits: str = ""
    confirming: bool = False
    arm_requested: bool = False
    write_requested: bool = False
    done: bool = False

    def __post_init__(self) -> None:
        for name in CHANNELS:
            self.pulses.setdefault(name, self.centre(name))
            self.marks.setdefault(name, {})
        if self.channel not in self.options.channels:
            self.channel = self.options.channels[0]

    def centre(self, channel: str) -> int:
        marked = self.marks.get(channel, {}).get("centre")
        return marked if marked is not None else getattr(self.start, channel).centre_us

    def go_neutral(self) -> None:
        for name in CHANNELS:
            self.pulses[name] = self.centre(name)

    @property
    def at_neutral(self) -> bool:
        return all(self.pulses[name] == self.centre(name) for name in CHANNELS)

    def describe(self) -> str:
        parts = []
        for name in CHANNELS:
            names = MARK_NAMES[name]
            marks = " ".join(
                f"{names[which]} {self.marks[name].get(which, '-')}"
                for which in ("low", "centre", "high")
            )
            parts.append(f"{name} {self.pulses[name]} us [{marks}]")
        return "; ".join(parts)

    def calibration(self) -> Calibration:
        """The start calibration with the marked pulses in place."""
        result = self.start
        for name in CHANNELS:
            marks = self.marks[name]
            channel: ChannelCalibration = getattr(result, name)
            channel = replace(
                channel,
                low_us=marks.get("low", channel.low_us),
                centre_us=marks.get("centre", channel.centre_us),
                high_us=marks.get("high", channel.high_us),
            )
            result = result.with_channel(name, channel)
        return result

    def _move(self, target: int) -> str:
        low, high = self.options.pulse_range_us
        target = max(low, min(high, target))
        current = self.pulses[self.channel]
        if self.channel == "throttle" and target != current:
            if not self.esc_armed and target != self.centre("throttle"):
                return "arm the ESC first (a): the throttle stays at neutral until then"
            cap = self.options.throttle_step_cap_us
            if abs(target - current) > cap:
                target = current + (cap if target > current else -cap)
        self.pulses[self.channel] = target
        return f"{self.channel} {target} us"

    def handle_key(self, key: str) -> list[str]:
        """Apply one key; returns the lines to show."""
        if self.confirming:
            if key == "\n":  # the end of the line that held `w`
                return []
            self.confirming = False
            if key == "y":
                self.write_requested = True
                return []
            return ["not written"]
        if key.isdigit():
            self.digits += key
            return []
        if key == "\n":
            if not self.digits:
                return []
            target, self.digits = int(self.digits), ""
            return [self._move(target)]
        self.digits = ""
        options = self.options
        if key in ("s", "t"):
            wanted = "steering" if key == "s" else "throttle"
            if wanted not in options.channels:
                return [f"this link cannot calibrate {wanted} pulses"]
            self.channel = wanted
            return [f"channel {wanted}: {self.pulses[wanted]} us"]
        steps = {
            ",": -options.small_step_us,
            ".": options.small_step_us,
            "<": -options.large_step_us,
            ">": options.large_step_us,
        }
        if key in steps:
            return [self._move(self.pulses[self.channel] + steps[key])]
        if key in ("l", "c", "h"):
            which = {"l": "low", "c": "centre", "h": "high"}[key]
            pulse = self.pulses[self.channel]
            self.marks[self.channel][which] = pulse
            return [f"marked {self.channel} {MARK_NAMES[self.channel][which]} = {pulse} us"]
        if key == "n":
            self.pulses[self.channel] = self.centre(self.channel)
            return [f"{self.channel} {self.pulses[self.channel]} us (centre)"]
        if key == "a":
            self.arm_requested = True
            return []
        if key == "p":
            return [self.describe()]
        if key == "w":
            try:
                self.calibration().validate("calibration")
            except CalibrationError as error:
                return [f"cannot write yet: {error}"]
            self.confirming = True
            return [self.describe(), "write this calibration? (y to confirm)"]
        if key == "q":
            self.done = True
            return []
        if key == "?":
            return [HELP]
        if key.strip():
            return [f"unknown key {key!r} (? for help)"]
        return []


def bench_calibration(start: Calibration, pulse_range_us: tuple[int, int]) -> Calibration:
    """End points at the edges of the range, centres kept: any pulse is reachable exactly."""
    low, high = pulse_range_us
    result = start
    for name in CHANNELS:
        channel: ChannelCalibration = getattr(start, name)
        centre = max(low + 1, min(high - 1, channel.centre_us))
        result = result.with_channel(
            name,
            ChannelCalibration(
                low_us=low,
                centre_us=centre,
                high_us=high,
                frequency_hz=channel.frequency_hz,
            ),
        )
    return result


def pulse_command(
    bench: Calibration, steering_us: int, throttle_us: int, tick: int, reason: Reason = Reason.OK
) -> Command:
    """The command that `bench` maps to exactly these pulses."""
    return Command(
        steering=value_from_pulse(steering_us, bench.steering),
        throttle=value_from_pulse(throttle_us, bench.throttle),
        tick=tick,
        reason=reason,
    )


def run_calibrate(
    bridge: MotorBridge,
    keys: KeySource,
    session: CalibrationSession,
    out_path: Path,
    clock: Clock,
    show: Callable[[str], None] = print,
) -> bool:
    """Drive the session until it is done. `bridge` must be open with
    `bench_calibration(...)`. Returns True when the file was written."""
    bench = bridge.calibration
    options = session.options
    period_ns = int(NS_PER_S / options.rate_hz)
    tick = 0
    written = False
    last_input_ns = clock.now_ns()
    next_send_ns = clock.now_ns()

    def send() -> None:
        nonlocal tick, next_send_ns
        bridge.send(
            pulse_command(bench, session.pulses["steering"], session.pulses["throttle"], tick)
        )
        tick += 1
        next_send_ns = clock.now_ns() + period_ns

    show(f"calibrating through {bridge.url}; ? for help")
    show(session.describe())
    try:
        while not session.done:
            now_ns = clock.now_ns()
            key = keys.read(max(0.0, (next_send_ns - now_ns) / NS_PER_S))
            now_ns = clock.now_ns()
            if key is None:
                if keys.ended:
                    show("end of input")
                    break
                if (
                    now_ns - last_input_ns >= options.idle_timeout_s * NS_PER_S
                    and not session.at_neutral
                ):
                    session.go_neutral()
                    show(f"no input for {options.idle_timeout_s:g} s: back to neutral")
            else:
                last_input_ns = now_ns
                for line in session.handle_key(key):
                    show(line)
            if session.arm_requested:
                session.arm_requested = False
                session.go_neutral()
                show(
                    f"arming: throttle neutral {session.centre('throttle')} us for "
                    f"{options.arm_seconds:g} s"
                )
                end_ns = clock.now_ns() + int(options.arm_seconds * NS_PER_S)
                while clock.now_ns() < end_ns:
                    send()
                    clock.sleep_until(min(next_send_ns, end_ns))
                session.esc_armed = True
                show("ESC armed: throttle nudges allowed (capped)")
            if session.write_requested:
                session.write_requested = False
                try:
                    save_calibration(session.calibration(), out_path)
                except OSError as error:  # nothing half-written: the old file stays
                    show(f"cannot write {out_path} ({error.strerror}); try w again or q")
                else:
                    written = True
                    show(f"wrote {out_path}")
            if key is not None or clock.now_ns() >= next_send_ns:
                send()
    except KeyboardInterrupt:
        show("interrupted")
    finally:
        session.go_neutral()
        if bridge.is_open:
            send()
        show("outputs at neutral" + ("" if written else "; nothing written"))
    return written


# --- sweep, ping, status --------------------------------------------------------------


def sweep_legs(channel: str, max_throttle: float) -> list[tuple[float, float]]:
    """Steering: centre -> left -> right -> centre. Throttle: neutral -> forward ->
    neutral -> reverse -> neutral, within +-max_throttle."""
    if channel == "steering":
        return [(0.0, -1.0), (-1.0, 1.0), (1.0, 0.0)]
    top = max_throttle
    return [(0.0, top), (top, 0.0), (0.0, -top), (-top, 0.0)]


def run_sweep(
    bridge: MotorBridge,
    channel: str,
    clock: Clock,
    seconds: float,
    max_throttle: float,
    rate_hz: float = 20.0,
    show: Callable[[str], None] = print,
) -> None:
    """Send the sweep at the loop rate; show the value and pulse at each turning point."""
    period_ns = int(NS_PER_S / rate_hz)
    legs = sweep_legs(channel, max_throttle)
    per_leg = max(2, int(seconds * rate_hz) // len(legs))
    steps: list[tuple[float, bool]] = []  # (value, a turning point to show)
    for start, end in legs:
        values = np.linspace(start, end, per_leg, endpoint=False)
        steps += [(float(value), index == 0) for index, value in enumerate(values)]
    steps.append((0.0, True))
    pulse_of = getattr(bridge.calibration, f"{channel}_us")
    deadline = clock.now_ns()
    for tick, (value, turning) in enumerate(steps):
        steering, throttle = (value, 0.0) if channel == "steering" else (0.0, value)
        bridge.send(Command(steering, throttle, tick))
        if turning:
            show(f"{channel} {value:+.2f} -> {pulse_of(value)} us")
        deadline += period_ns
        clock.sleep_until(deadline)


@dataclass(frozen=True)
class PingResult:
    sent: int
    rtts_ms: list[float]
    own_ping: bool = True  # False: the bridge has no ping(); samples are its own measurements

    @property
    def lost(self) -> int:
        return self.sent - len(self.rtts_ms)

    def percentile(self, q: float) -> float | None:
        return float(np.percentile(self.rtts_ms, q)) if self.rtts_ms else None


def wait_for_link(bridge: MotorBridge, clock: Clock, timeout_s: float = 0.5) -> bool:
    """Give the other end a moment to be heard from (its first status or heartbeat)."""
    deadline = clock.now_ns() + int(timeout_s * NS_PER_S)
    while not (connected := bridge.health().connected) and clock.now_ns() < deadline:
        clock.sleep_until(clock.now_ns() + 10_000_000)
    return connected


def run_ping(
    bridge: MotorBridge, count: int, timeout_s: float, interval_s: float, clock: Clock
) -> PingResult:
    """Round trips through the bridge's own `ping(timeout_s) -> ms | None` where it has one.
    Otherwise: neutral disarmed commands, keeping each new round-trip time the bridge
    reports in health() (it measures on its own schedule, so fewer samples than pings)."""
    wait_for_link(bridge, clock)
    rtts: list[float] = []
    ping = getattr(bridge, "ping", None)
    previous: float | None = None  # the first measurement of this session counts
    deadline = clock.now_ns()
    for tick in range(count):
        if callable(ping):
            rtt = ping(timeout_s)
        else:
            bridge.send(Command.neutral(tick, Reason.SHUTDOWN))
            # Read often: the bridge timestamps an answer when it reads it.
            wait_until = clock.now_ns() + int(timeout_s * NS_PER_S)
            while (measured := bridge.health().rtt_ms) == previous and clock.now_ns() < wait_until:
                clock.sleep_until(clock.now_ns() + 2_000_000)
            rtt = measured if measured != previous else None
            previous = measured
        if rtt is not None:
            rtts.append(rtt)
        deadline += int(interval_s * NS_PER_S)
        clock.sleep_until(deadline)
    return PingResult(count, rtts, own_ping=callable(ping))


def health_line(bridge: MotorBridge) -> str:
    health = bridge.health()

    def ms(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f} ms"

    state = "up" if health.connected else "DOWN"
    flags = [name for name in ("failsafe", "estop") if getattr(health, name)]
    return (
        f"link {state}  rtt {ms(health.rtt_ms)}  status age {ms(health.status_age_ms)}  "
        f"good {health.good_frames}  crc errors {health.crc_errors}  "
        f"gaps {health.sequence_gaps}  firmware {health.firmware_version or '-'}"
        + (f"  [{' '.join(flags)}]" if flags else "")
        + (f"  ({health.detail})" if health.detail else "")
    )


# --- emulators for --emulate ----------------------------------------------------------


@contextlib.contextmanager
def emulator_for(url: str) -> Iterator[object | None]:
    """Run the node emulator that answers `url` in this process, on a thread."""
    if not url.startswith("can:"):
        raise UserError(
            f"{url}: --emulate runs CAN node emulators; for a serial link start "
            "`mac-bench emulate --pty` and use the pty path it prints"
        )
    from firmware_bridge.can_bridge import parse_can_url
    from firmware_bridge.can_emulator import EmulatorThread, MacNodeEmulator, VescNodeEmulator

    config = parse_can_url(url)
    if config.profile == "mac":
        emulator = MacNodeEmulator(config.channel, config.node, WallClock(), config.interface)
    else:
        emulator = VescNodeEmulator(config.channel, config.node, WallClock(), config.interface)
    with EmulatorThread(emulator) as running:
        yield running


@contextlib.contextmanager
def opened_bridge(
    url: str, calibration: Calibration, clock: Clock, emulate: bool
) -> Iterator[MotorBridge]:
    with emulator_for(url) if emulate else contextlib.nullcontext():
        bridge = open_bridge(url, clock, calibration)
        bridge.open()
        try:
            yield bridge
        finally:
            bridge.close()


def link_limits(url: str) -> tuple[tuple[int, int], tuple[str, ...]]:
    """Pulse range and calibratable channels of the link behind `url`."""
    if url.startswith("can:"):
        from firmware_bridge.can_bridge import parse_can_url
        from firmware_bridge.can_protocol import VESC_SERVO_RANGE_US

        if parse_can_url(url).profile == "vesc":
            # The VESC drives throttle as duty / rpm, not as a pulse: only steering has one.
            return VESC_SERVO_RANGE_US, ("steering",)
    return (PULSE_MIN_US, PULSE_MAX_US), CHANNELS


# --- command line ---------------------------------------------------------------------


def _show_now(line: str) -> None:
    print(line, flush=True)


def _start_calibration(path: str | None) -> Calibration:
    return load_calibration(path) if path else Calibration()


def command_calibrate(args: argparse.Namespace) -> int:
    out_path = Path(args.out)
    if not out_path.parent.is_dir():
        raise UserError(f"--out {out_path}: folder {out_path.parent} does not exist")
    start = _start_calibration(args.calibration)
    pulse_range, channels = link_limits(args.bridge)
    options = CalibrateOptions(
        small_step_us=args.small_step,
        large_step_us=args.large_step,
        throttle_step_cap_us=args.throttle_step_cap,
        idle_timeout_s=args.idle_timeout,
        arm_seconds=args.arm_seconds,
        pulse_range_us=pulse_range,
        channels=channels,
    )
    session = CalibrationSession(start, options)
    clock = WallClock()
    bench = bench_calibration(start, pulse_range)
    with opened_bridge(args.bridge, bench, clock, args.emulate) as bridge:
        with terminal_keys(sys.stdin) as keys:
            # Flushed lines: a person (or a script) waits for each answer.
            run_calibrate(bridge, keys, session, out_path, clock, show=_show_now)
    return 0


def command_sweep(args: argparse.Namespace) -> int:
    if not 0.0 < args.max_throttle <= 1.0:
        raise UserError(f"--max-throttle {args.max_throttle}: expected a value in (0, 1]")
    calibration = _start_calibration(args.calibration)
    clock = WallClock()
    with opened_bridge(args.bridge, calibration, clock, args.emulate) as bridge:
        try:
            run_sweep(bridge, args.channel, clock, args.seconds, args.max_throttle)
        except KeyboardInterrupt:
            print("interrupted: back to neutral")
    return 0


def command_ping(args: argparse.Namespace) -> int:
    if args.count < 1:
        raise UserError(f"-n {args.count}: expected at least 1")
    clock = WallClock()
    with opened_bridge(args.bridge, Calibration(), clock, args.emulate) as bridge:
        result = run_ping(bridge, args.count, args.timeout_ms / 1000, args.interval, clock)
        p50, p99 = result.percentile(50), result.percentile(99)
        summary = f"{result.sent} round trips, {len(result.rtts_ms)} answered, {result.lost} lost"
        if not result.own_ping:
            summary = (
                f"{result.sent} pings; this bridge measures round trips on its own schedule: "
                f"{len(result.rtts_ms)} fresh samples"
            )
        if p50 is not None and p99 is not None:
            summary += f"; rtt p50 {p50:.3f} ms, p99 {p99:.3f} ms"
        print(summary)
        print(health_line(bridge))
    return 0 if result.rtts_ms else 1


def command_status(args: argparse.Namespace) -> int:
    clock = WallClock()
    with opened_bridge(args.bridge, Calibration(), clock, args.emulate) as bridge:
        printed = 0
        deadline = clock.now_ns()
        try:
            while args.count is None or printed < args.count:
                deadline += int(args.interval * NS_PER_S)
                clock.sleep_until(deadline)
                print(health_line(bridge), flush=True)
                printed += 1
        except KeyboardInterrupt:
            pass
    return 0


def command_emulate(args: argparse.Namespace) -> int:
    if args.pty:
        try:
            from firmware_bridge.emulator import main as serial_emulator_main
        except ImportError as error:
            raise UserError(f"the serial firmware emulator is not available ({error})") from None
        # The serial emulator's own entry point checks these options and prints the pty path.
        forwarded = ["--pty"]
        for option, value in (
            ("--link", args.link),
            ("--duration", args.duration),
            ("--watchdog-ms", args.watchdog_ms),
            ("--status-ms", args.status_ms),
        ):
            if value is not None:
                forwarded += [option, str(value)]
        if args.verbose:
            forwarded.append("--verbose")
        return serial_emulator_main(forwarded)
    from firmware_bridge.can_bridge import parse_can_url
    from firmware_bridge.can_emulator import MacNodeEmulator, VescNodeEmulator

    config = parse_can_url(args.can)
    if config.interface == "virtual":
        raise UserError(
            f"{args.can}: python-can's virtual bus lives inside one process; use --emulate on "
            "the bench command instead, or a vcan device (can://socketcan/vcan0)"
        )
    from firmware_bridge.bridge import BridgeError

    try:
        if config.profile == "mac":
            emulator = MacNodeEmulator(config.channel, config.node, WallClock(), config.interface)
        else:
            emulator = VescNodeEmulator(config.channel, config.node, WallClock(), config.interface)
    except Exception as error:  # python-can raises many kinds for a missing device
        raise BridgeError(f"{args.can}: cannot open the CAN bus ({error})") from None
    print(
        f"emulating a {config.profile} node, id {config.node}, on {config.interface}/"
        f"{config.channel}; Ctrl-C stops",
        flush=True,
    )
    stop = threading.Event()
    if args.duration is not None:
        threading.Timer(args.duration, stop.set).start()
    try:
        emulator.serve(stop)
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = UsageErrorParser(prog="mac-bench", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)

    def bridge_command(name: str, help_text: str, epilog: str = "") -> argparse.ArgumentParser:
        sub = commands.add_parser(
            name,
            help=help_text,
            description=help_text,
            epilog=epilog or None,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        sub.add_argument("--bridge", required=True, help="bridge URL, e.g. can://virtual/bench")
        sub.add_argument(
            "--emulate",
            action="store_true",
            help="run the CAN node emulator for the URL in this process",
        )
        return sub

    calibrate = bridge_command(
        "calibrate",
        "interactive actuator calibration: single keys in a terminal, or one key per "
        "character of each line piped to stdin",
        epilog=HELP,
    )
    calibrate.add_argument("--out", default="calibration.toml", help="file to write")
    calibrate.add_argument("--calibration", help="start from this calibration file")
    calibrate.add_argument("--small-step", type=int, default=5, metavar="US")
    calibrate.add_argument("--large-step", type=int, default=50, metavar="US")
    calibrate.add_argument(
        "--throttle-step-cap",
        type=int,
        default=25,
        metavar="US",
        help="most one key press moves the throttle",
    )
    calibrate.add_argument(
        "--idle-timeout",
        type=float,
        default=15.0,
        metavar="S",
        help="back to neutral after this long without a key",
    )
    calibrate.add_argument(
        "--arm-seconds",
        type=float,
        default=3.0,
        metavar="S",
        help="neutral hold of the ESC arming sequence",
    )
    calibrate.set_defaults(handler=command_calibrate)

    sweep = bridge_command("sweep", "slow sweep through the calibrated range and back")
    sweep.add_argument("--channel", choices=CHANNELS, required=True)
    sweep.add_argument("--calibration", help="calibration file (default: 1000-2000 us)")
    sweep.add_argument("--seconds", type=float, default=6.0)
    sweep.add_argument(
        "--max-throttle", type=float, default=0.3, help="throttle sweeps within +-this (0-1]"
    )
    sweep.set_defaults(handler=command_sweep)

    ping = bridge_command("ping", "round trips, RTT p50/p99, error counters, firmware")
    ping.add_argument("-n", dest="count", type=int, default=20)
    ping.add_argument("--timeout-ms", type=float, default=100.0)
    ping.add_argument("--interval", type=float, default=0.05, metavar="S")
    ping.set_defaults(handler=command_ping)

    status = bridge_command("status", "live link health until Ctrl-C")
    status.add_argument("--interval", type=float, default=0.5, metavar="S")
    status.add_argument("--count", type=int, default=None, help="stop after this many lines")
    status.set_defaults(handler=command_status)

    emulate = commands.add_parser("emulate", help="run a firmware / node emulator")
    target = emulate.add_mutually_exclusive_group(required=True)
    target.add_argument("--pty", action="store_true", help="serial firmware on a pseudo terminal")
    target.add_argument("--can", metavar="URL", help="CAN node on a socketcan/vcan device")
    emulate.add_argument("--link", help="--pty: also keep a symlink to the pty here")
    emulate.add_argument("--duration", type=float, help="stop after this many seconds")
    emulate.add_argument("--watchdog-ms", type=int, help="--pty: boot watchdog timeout")
    emulate.add_argument("--status-ms", type=int, help="--pty: boot STATUS period")
    emulate.add_argument("--verbose", action="store_true", help="--pty: print pulse changes")
    emulate.set_defaults(handler=command_emulate)
    return parser


@cli_errors
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
