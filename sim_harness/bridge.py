"""`sim://[TRACK]` — the direct motor bridge to the simulated car.

No wire and no firmware: each command goes through the calibration (`pulse_us`, the one
mapping every bridge uses) and the resulting pulse widths are put straight on the
simulated servo and ESC lines. What the car then does is up to the simulated actuators
(which read the pulses back through the same calibration). Use it to take the link out of
an experiment; `serial-emu` (the default in the harness) keeps the whole chain.

In the SIL harness the bridge is handed the shared `SimRunner` (`runner=`). Opened from a
URL alone (`mac-run --source sim:TRACK --bridge sim://TRACK`), it drives the world the
`sim:TRACK` source opened (`sim://` with no name: the only one open); open the source first
(mac-run does).
"""

from __future__ import annotations

from urllib.parse import urlsplit

from firmware_bridge.bridge import BridgeError, MotorBridge
from firmware_bridge.calibration import Calibration
from mac_runtime.clock import Clock
from mac_runtime.messages import BridgeHealth, Command
from sim_harness.runner import Pulses, SimRunner, find_runner


class SimBridge(MotorBridge):
    """Commands -> calibrated pulse widths -> the simulated servo and ESC."""

    def __init__(
        self,
        url: str,
        clock: Clock,
        calibration: Calibration | None = None,
        runner: SimRunner | None = None,
    ) -> None:
        super().__init__(url, clock, calibration)
        self._given_runner = runner
        self.runner: SimRunner | None = runner
        # Idle lines until the first command: the servo holds, the ESC stays neutral.
        self._pulses: Pulses = (None, None)
        self.commands_sent = 0

    @property
    def pulses(self) -> Pulses:
        """(steering_us, throttle_us) on the lines now."""
        return self._pulses

    def _open(self) -> None:
        runner = self._given_runner
        if runner is None:
            parts = urlsplit(self.url)
            name = (parts.netloc + parts.path).strip("/")
            runner = find_runner(name)
            if runner is None:
                target = f"sim:{name}" if name else "sim:TRACK"
                raise BridgeError(
                    f"{self.url}: no simulated car to drive; open the source {target} first "
                    "(mac-run --source sim:TRACK --bridge sim://TRACK)"
                )
        self.runner = runner
        runner.pulse_source = lambda: self._pulses

    def _send(self, command: Command) -> None:
        assert self.runner is not None
        # The car moved with the old pulses until now (a no-op in lockstep).
        self.runner.advance_to(self.clock.now_ns())
        calibration = self.calibration
        self._pulses = (
            calibration.steering_us(command.steering),
            calibration.throttle_us(command.throttle),
        )
        self.commands_sent += 1

    def _health(self) -> BridgeHealth:
        return BridgeHealth(connected=True, good_frames=self.commands_sent, detail="direct")

    def _close(self) -> None:
        if self._given_runner is None:
            self.runner = None
