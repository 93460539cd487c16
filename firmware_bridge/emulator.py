"""Firmware emulator: the board's behaviour (docs/protocol.md, section 6) on an injected clock.

`FirmwareEmulator` is a Python twin of firmware_bridge/firmware/controller.c; the tests hold
the two to the same bytes out and the same pulses for the same bytes in at the same times.
It behaves like a board whose main loop runs infinitely fast: the command watchdog trips
exactly `watchdog_ms` after the last accepted COMMAND and each STATUS leaves at its due time,
however rarely it is asked.

    clock = VirtualClock()
    board = FirmwareEmulator(clock)              # boots neutral, FAILSAFE (boot)
    board.receive(wire_bytes)                    # bytes from the host, at clock.now_ns()
    replies = board.poll()                       # STATUS/PONG bytes due by now
    steering_us, throttle_us = board.pulses()    # what the PWM pins output now
    board.failsafe, board.failsafe_reason, board.good_frames, board.crc_errors, ...
    board.set_estop_input(True)                  # the e-stop pin

In-process link for the SIL harness and tests, lockstep on the same virtual clock:

    port = EmulatedSerialPort(board)             # pyserial-like: write/read/in_waiting/close
    bridge = SerialBridge("emulator://", clock, calibration, port=port)
    port.unplug(); port.plug_in(reboot=True)     # the USB device vanishes and returns

On a pseudo terminal, so host code can be tried without a board:

    python -m firmware_bridge.emulator --pty [--link /tmp/ttyMAC0] [--verbose]

prints the device path (`serial:///dev/pts/N` works as a bridge URL); `run_pty_emulator()`
is the same as a function, and `PtyEmulator` runs it in a background thread.

Time resolution is 1 us (the board's is 4 us); transmission time on the wire is not modelled.
A FirmwareEmulator is not thread-safe: PtyEmulator guards its own with `lock`.
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import replace

import serial

from firmware_bridge import protocol
from firmware_bridge.protocol import (
    Config,
    FailsafeReason,
    FrameDecoder,
    MessageType,
    Status,
)
from mac_runtime.clock import Clock, WallClock
from mac_runtime.errors import UserError, cli_errors

FIRMWARE_VERSION = (1, 0, 0)  # MAC_FIRMWARE_MAJOR/MINOR/PATCH in controller.h
# A clock jump longer than this many STATUS periods sends only the latest ones (no flood).
MAX_STATUS_CATCH_UP = 100


class FirmwareEmulator:
    """The board's state machine, fed bytes and read back at the injected clock's time."""

    def __init__(
        self,
        clock: Clock,
        config: Config | None = None,
        *,
        watchdog_reset: bool = False,
        firmware_version: tuple[int, int, int] = FIRMWARE_VERSION,
    ) -> None:
        self.clock = clock
        self.firmware_version = firmware_version
        # Only the test harness sets a non-default boot config: the real board boots with
        # Config()'s values (controller.c, mac_config_defaults).
        self._boot_config = config if config is not None else Config()
        problem = self._boot_config.problem()
        if problem is not None:
            raise ValueError(f"emulator boot config: {problem}")
        self.reboot(watchdog_reset=watchdog_reset)

    # --- lifecycle ----------------------------------------------------------------------
    def reboot(self, watchdog_reset: bool = False) -> None:
        """Power-on or reset: everything but the clock starts over."""
        now_us = self._now_us()
        self.decoder = FrameDecoder()
        self.config = self._boot_config
        self.configured = False
        self.estop_input = False
        self.watchdog_reset = watchdog_reset
        self._have_sequence = False
        self.last_sequence = 0
        self._tx_sequence = 0
        self._boot_us = now_us
        self._last_command_us = now_us
        self._next_status_us = now_us
        self.good_frames = 0
        self.sequence_gaps = 0
        self.rejected_frames = 0
        self._output = bytearray()
        self._go_neutral(FailsafeReason.BOOT)

    # --- inputs -------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        """Bytes from the host, arriving at the clock's current time."""
        now_us = self._now_us()
        self._advance(now_us, inclusive=False)
        decoder = self.decoder
        before = decoder.counters.rejected
        for frame in decoder.feed(data):
            self._handle(frame, now_us)
        self.rejected_frames += decoder.counters.rejected - before
        self._enforce_estop()

    def set_estop_input(self, pressed: bool) -> None:
        """The e-stop pin, already translated through the active-level setting."""
        self._advance(self._now_us(), inclusive=False)
        self.estop_input = bool(pressed)
        self._enforce_estop()

    # --- outputs ------------------------------------------------------------------------
    def poll(self) -> bytes:
        """Bytes the board has sent by now (STATUS on schedule, PONG answers)."""
        self._advance(self._now_us(), inclusive=True)
        output = bytes(self._output)
        self._output.clear()
        return output

    def pulses(self) -> tuple[int, int]:
        """(steering_us, throttle_us) on the PWM pins at the clock's current time."""
        self._advance(self._now_us(), inclusive=True)
        return self._steering_us, self._throttle_us

    @property
    def frame_rate_hz(self) -> float:
        return self.config.frame_rate_centihz / 100.0

    @property
    def armed(self) -> bool:
        """Applying the host's pulses (not neutral by the host's or its own choice)."""
        self._advance(self._now_us(), inclusive=True)
        return self._armed

    @property
    def failsafe_reason(self) -> FailsafeReason:
        self._advance(self._now_us(), inclusive=True)
        return self._failsafe_reason

    @property
    def failsafe(self) -> bool:
        """Holding neutral on its own (boot, watchdog, e-stop input, new config)."""
        return self.failsafe_reason != FailsafeReason.NONE

    @property
    def crc_errors(self) -> int:
        return self.decoder.counters.crc_errors

    def status(self) -> Status:
        """The STATUS the board would send now."""
        self._advance(self._now_us(), inclusive=True)
        return self._status(self._now_us())

    # --- the state machine (controller.c) ------------------------------------------------
    def _now_us(self) -> int:
        return self.clock.now_ns() // 1000

    def _go_neutral(self, reason: FailsafeReason) -> None:
        self._armed = False
        self._failsafe_reason = reason
        self._steering_us = self.config.steering_neutral_us
        self._throttle_us = self.config.throttle_neutral_us

    def _enforce_estop(self) -> None:
        # The board re-reads the pin every pass of its loop.
        if self.estop_input:
            self._go_neutral(FailsafeReason.ESTOP_INPUT)

    def _check_watchdog(self, at_us: int) -> None:
        if self._armed and at_us - self._last_command_us >= self.config.watchdog_ms * 1000:
            self._go_neutral(FailsafeReason.TIMEOUT)

    def _advance(self, now_us: int, inclusive: bool) -> None:
        """Run every event due before now (and at now if `inclusive`), in time order."""
        limit_us = now_us if inclusive else now_us - 1
        period_us = self.config.status_period_ms * 1000
        behind = (limit_us - self._next_status_us) // period_us
        if behind > MAX_STATUS_CATCH_UP:
            self._next_status_us += (behind - MAX_STATUS_CATCH_UP) * period_us
        while self._next_status_us <= limit_us:
            due_us = self._next_status_us
            self._check_watchdog(due_us)
            self._queue(self._status(due_us))
            self._next_status_us = due_us + self.config.status_period_ms * 1000
        self._check_watchdog(limit_us)

    def _status(self, at_us: int) -> Status:
        flags = (
            (protocol.STATUS_FAILSAFE if self._failsafe_reason != FailsafeReason.NONE else 0)
            | (protocol.STATUS_ARMED if self._armed else 0)
            | (protocol.STATUS_ESTOP_INPUT if self.estop_input else 0)
            | (protocol.STATUS_CONFIGURED if self.configured else 0)
            | (protocol.STATUS_WATCHDOG_RESET if self.watchdog_reset else 0)
        )
        return Status(
            steering_us=self._steering_us,
            throttle_us=self._throttle_us,
            flags=flags,
            failsafe_reason=self._failsafe_reason,
            good_frames=self.good_frames,
            crc_errors=self.decoder.counters.crc_errors,
            sequence_gaps=self.sequence_gaps,
            rejected_frames=self.rejected_frames,
            last_sequence=self.last_sequence,
            uptime_ms=(at_us - self._boot_us) // 1000,
            firmware_version=self.firmware_version,
        )

    def _queue(self, message: protocol.Message) -> None:
        self._output += protocol.encode_frame(message, self._tx_sequence)
        self._tx_sequence = (self._tx_sequence + 1) & 0xFFFF

    def _handle(self, frame: protocol.Frame, now_us: int) -> None:
        if frame.type == MessageType.CONFIG:
            self._apply_config(frame)
            return
        if frame.type not in (MessageType.COMMAND, MessageType.PING):
            self.rejected_frames += 1  # a board-to-host type: not for us
            return
        if self._have_sequence:
            ahead = protocol.sequence_ahead(frame.sequence, self.last_sequence)
            if ahead == 0:
                self.rejected_frames += 1  # duplicate or delayed
                return
            self.sequence_gaps += ahead - 1
        self._have_sequence = True
        self.last_sequence = frame.sequence
        self.good_frames += 1
        message = protocol.parse_message(frame)
        if isinstance(message, protocol.Command):
            self._apply_command(message, now_us)
        elif isinstance(message, protocol.Ping):
            pong = protocol.Pong(message.host_time_us, now_us - self._boot_us)
            self._queue(pong)

    def _apply_config(self, frame: protocol.Frame) -> None:
        config = protocol.parse_message(frame)
        assert isinstance(config, Config)
        if config.problem() is not None:
            self.rejected_frames += 1
            return
        self.config = config
        self.configured = True
        self._have_sequence = True
        self.last_sequence = frame.sequence
        self.good_frames += 1
        self._go_neutral(FailsafeReason.CONFIG)

    def _apply_command(self, command: protocol.Command, now_us: int) -> None:
        self._last_command_us = now_us
        if command.armed and not command.estop and not self.estop_input:
            config = self.config
            self._armed = True
            self._failsafe_reason = FailsafeReason.NONE
            self._steering_us = min(
                max(command.steering_us, config.steering_min_us), config.steering_max_us
            )
            self._throttle_us = min(
                max(command.throttle_us, config.throttle_min_us), config.throttle_max_us
            )
        else:
            self._go_neutral(
                FailsafeReason.ESTOP_INPUT if self.estop_input else FailsafeReason.NONE
            )


class EmulatedSerialPort:
    """A pyserial-like port whose other end is a FirmwareEmulator in this process.

    Writes go to the emulator at the emulator clock's time; reads return what it has sent by
    then. `unplug()` makes it behave like a vanished USB device (every call raises
    serial.SerialException, `open()` too) until `plug_in()`. The emulator keeps running
    meanwhile (its watchdog trips), as a powered board would.
    """

    def __init__(self, emulator: FirmwareEmulator) -> None:
        self.emulator = emulator
        self.plugged = True
        self.is_open = True
        self._received = bytearray()
        self.bytes_written = 0

    def _check(self) -> None:
        if not self.plugged:
            raise serial.SerialException("emulated device disconnected")
        if not self.is_open:
            raise serial.PortNotOpenError()

    def open(self) -> None:
        if not self.plugged:
            raise serial.SerialException("emulated device not present")
        self.is_open = True
        self._received.clear()

    def close(self) -> None:
        self.is_open = False

    def write(self, data: bytes) -> int:
        self._check()
        self.emulator.receive(bytes(data))
        self.bytes_written += len(data)
        return len(data)

    @property
    def in_waiting(self) -> int:
        self._check()
        self._received += self.emulator.poll()
        return len(self._received)

    def read(self, size: int = 1) -> bytes:
        self._check()
        self._received += self.emulator.poll()
        data = bytes(self._received[:size])
        del self._received[:size]
        return data

    def reset_input_buffer(self) -> None:
        self._check()
        self.emulator.poll()
        self._received.clear()

    def flush(self) -> None:
        self._check()

    def unplug(self) -> None:
        self.plugged = False
        self.is_open = False
        self._received.clear()

    def plug_in(self, reboot: bool = True) -> None:
        """The device is back; `reboot` if it lost power (USB re-enumeration usually does)."""
        self.plugged = True
        if reboot:
            self.emulator.reboot()


class PtyEmulator:
    """A FirmwareEmulator behind a pseudo terminal, served by a background thread.

    Host code opens `path` like a USB serial device. `link_path`, if given, is kept as a
    symlink to the current pty (like udev's /dev/serial/by-id links), so `replug()` can make
    the device vanish and come back under the same name.
    """

    def __init__(
        self,
        config: Config | None = None,
        *,
        clock: Clock | None = None,
        link_path: str | os.PathLike[str] | None = None,
        poll_interval_s: float = 0.002,
    ) -> None:
        self.clock = clock if clock is not None else WallClock()
        self.emulator = FirmwareEmulator(self.clock, config)
        self.link_path = os.fspath(link_path) if link_path is not None else None
        self.poll_interval_s = poll_interval_s
        self.lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._device = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def path(self) -> str:
        """The name host code opens: the link if there is one, else the pty itself."""
        return self.link_path if self.link_path is not None else self._device

    def __enter__(self) -> PtyEmulator:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def start(self) -> str:
        with self.lock:
            self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="pty-emulator", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            self._close_pty()
        if self.link_path is not None and os.path.islink(self.link_path):
            os.unlink(self.link_path)

    def unplug(self) -> None:
        """The device vanishes: the pty closes, so the host's reads and writes fail."""
        with self.lock:
            self._close_pty()

    def plug_in(self, reboot: bool = True) -> str:
        """The device returns (a new pty; the link, if any, now points to it)."""
        with self.lock:
            if reboot:
                self.emulator.reboot()
            self._open_pty()
        return self.path

    def replug(self, reboot: bool = True) -> str:
        self.unplug()
        return self.plug_in(reboot)

    def pulses(self) -> tuple[int, int]:
        with self.lock:
            return self.emulator.pulses()

    def status(self) -> Status:
        with self.lock:
            return self.emulator.status()

    def set_estop_input(self, pressed: bool) -> None:
        with self.lock:
            self.emulator.set_estop_input(pressed)

    # --- internals (called with the lock held) -------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        # Raw at once: the default line discipline would echo the board's bytes back to it
        # and hold input until a newline. Our end never blocks: a board's UART just sends.
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._device = os.ttyname(slave)
        if self.link_path is not None:
            temporary = f"{self.link_path}.{os.getpid()}.tmp"
            if os.path.lexists(temporary):
                os.unlink(temporary)
            os.symlink(self._device, temporary)
            os.replace(temporary, self.link_path)

    def _close_pty(self) -> None:
        # We keep the slave open while serving so our reads never see a hang-up between
        # host connections; closing both makes the host's side fail like a vanished device.
        for descriptor in (self._master, self._slave):
            if descriptor is not None:
                os.close(descriptor)
        self._master = self._slave = None

    def _serve(self) -> None:
        while not self._stop.is_set():
            master = self._master
            if master is None:
                time.sleep(self.poll_interval_s)
                continue
            data = b""
            try:
                readable, _, _ = select.select([master], [], [], self.poll_interval_s)
                if readable:
                    data = os.read(master, 4096)
            except (OSError, ValueError):
                continue  # closed under us by unplug(); the next pass sees the new state
            with self.lock:
                if self._master != master:
                    continue
                if data:
                    self.emulator.receive(data)
                output = self.emulator.poll()
                if output:
                    try:
                        os.write(master, output)
                    except OSError:
                        pass  # nobody reading: the bytes are lost, as on a real UART


def run_pty_emulator(
    config: Config | None = None,
    *,
    link_path: str | None = None,
    duration_s: float | None = None,
    verbose: bool = False,
    announce: Callable[[str], None] = print,
    stop_event: threading.Event | None = None,
) -> int:
    """Serve the emulator on a pty: announce its path, run until Ctrl-C, `duration_s` or
    `stop_event`. With `verbose`, print the pulses to stderr whenever they change."""
    stop_event = stop_event if stop_event is not None else threading.Event()
    with PtyEmulator(config, link_path=link_path) as server:
        announce(server.path)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        last_report = None
        try:
            while not stop_event.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop_event.wait(0.1)
                if verbose:
                    status = server.status()
                    if status.armed:
                        state = "armed"
                    elif status.failsafe:
                        state = f"failsafe ({status.failsafe_reason.name.lower()})"
                    else:
                        state = "disarmed"
                    report = (
                        f"steering {status.steering_us} us  throttle {status.throttle_us} us  "
                        f"{state}"
                    )
                    if report != last_report:
                        print(report, file=sys.stderr, flush=True)
                        last_report = report
        except KeyboardInterrupt:
            pass
    return 0


@cli_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m firmware_bridge.emulator",
        description="Run the MAC firmware emulator on a pseudo terminal and print its path.",
    )
    parser.add_argument(
        "--pty",
        action="store_true",
        required=True,
        help="serve on a pseudo terminal (the only mode)",
    )
    parser.add_argument("--link", help="also keep a symlink to the pty at this path")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--watchdog-ms", type=int, help="boot watchdog timeout (default 100)")
    parser.add_argument("--status-ms", type=int, help="boot STATUS period (default 20)")
    parser.add_argument("--verbose", action="store_true", help="print pulses as they change")
    arguments = parser.parse_args(argv)
    config = Config()
    if arguments.watchdog_ms is not None:
        config = replace(config, watchdog_ms=arguments.watchdog_ms)
    if arguments.status_ms is not None:
        config = replace(config, status_period_ms=arguments.status_ms)
    problem = config.problem()
    if problem is not None:
        raise UserError(f"emulator options: {problem}")
    if (
        arguments.link is not None
        and os.path.exists(arguments.link)
        and not os.path.islink(arguments.link)
    ):
        raise UserError(f"--link {arguments.link}: exists and is not a symlink; pick another path")
    return run_pty_emulator(
        config, link_path=arguments.link, duration_s=arguments.duration, verbose=arguments.verbose
    )


if __name__ == "__main__":
    sys.exit(main())
