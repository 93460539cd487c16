"""Per-tick records of the control loop, and where they go.

`TubTelemetry` appends one DonkeyCar tub v2 record per tick through `mac_runtime.tub.TubWriter`,
which flushes every record line as it writes it, so `kill -9` loses at most the tick in
flight and the tub stays readable. Keys: DonkeyCar's `pilot/angle`, `pilot/throttle` (the
command actually sent) and `user/mode`, plus the loop's own `loop/...` and `safety/...` keys
(TELEMETRY_KEYS). Camera frames are optional (`frames=True`).

`MemoryTelemetry` keeps the records in a list (tests, the SIL harness).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mac_runtime.messages import Command, RgbdFrame
from mac_runtime.tub import DEPTH_KEY, IMAGE_KEY, TubWriter

# DonkeyCar's user/mode when the pilot drives both steering and throttle.
PILOT_MODE = "local"

# key -> DonkeyCar tub type
TELEMETRY_KEYS: dict[str, str] = {
    "pilot/angle": "float",
    "pilot/throttle": "float",
    "user/mode": "str",
    "loop/tick": "int",
    "loop/deadline_ns": "int",
    "loop/capture_ns": "int",
    "loop/frame_sequence": "int",
    "loop/frame_reused": "boolean",
    "loop/emit_ns": "int",
    "loop/infer_ms": "float",
    "loop/overhead_ms": "float",
    "loop/deadline_miss": "boolean",
    "loop/skipped": "int",
    "pilot/raw_angle": "float",
    "pilot/raw_throttle": "float",
    "safety/reason": "str",
}


@dataclass(frozen=True, slots=True)
class TickRecord:
    """What one tick did. Times on the loop's clock (monotonic ns); None = did not happen."""

    tick: int
    deadline_ns: int
    command: Command
    emit_ns: int
    capture_ns: int | None = None
    frame_sequence: int | None = None
    frame_reused: bool = False
    infer_ms: float | None = None
    overhead_ms: float = 0.0
    deadline_miss: bool = False
    skipped_before: int = 0  # ticks skipped just before this one
    raw_steering: float | None = None
    raw_throttle: float | None = None

    def to_tub_record(self) -> dict[str, Any]:
        return {
            "pilot/angle": self.command.steering,
            "pilot/throttle": self.command.throttle,
            "user/mode": PILOT_MODE,
            "loop/tick": self.tick,
            "loop/deadline_ns": self.deadline_ns,
            "loop/capture_ns": self.capture_ns,
            "loop/frame_sequence": self.frame_sequence,
            "loop/frame_reused": self.frame_reused,
            "loop/emit_ns": self.emit_ns,
            "loop/infer_ms": self.infer_ms,
            "loop/overhead_ms": self.overhead_ms,
            "loop/deadline_miss": self.deadline_miss,
            "loop/skipped": self.skipped_before,
            # JSON has no NaN: a non-finite raw output is recorded as null (safety/reason
            # says `nan`).
            "pilot/raw_angle": _finite_or_none(self.raw_steering),
            "pilot/raw_throttle": _finite_or_none(self.raw_throttle),
            "safety/reason": self.command.reason.value,
        }


def _finite_or_none(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


class Telemetry(ABC):
    """Where tick records go. `record` is called once per tick, after the command is sent."""

    @abstractmethod
    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None: ...

    def close(self) -> None:  # noqa: B027 - optional hook
        pass

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class MemoryTelemetry(Telemetry):
    def __init__(self) -> None:
        self.records: list[TickRecord] = []

    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None:
        self.records.append(record)


class TubTelemetry(Telemetry):
    """One tub v2 record per tick (new tub, or appended to an existing one as a new
    session). With `frames`, the RGB frame (and depth, if `depth`) of the tick goes along."""

    def __init__(
        self,
        path: str | Path,
        frames: bool = False,
        depth: bool = False,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        keys = dict(TELEMETRY_KEYS)
        if frames:
            keys[IMAGE_KEY] = "image_array"
            if depth:
                keys[DEPTH_KEY] = "depth_array"
        self.frames = frames
        self.depth = frames and depth
        self.path = Path(path)
        self.writer = TubWriter(self.path, list(keys), list(keys.values()), metadata=metadata)
        self.written = 0

    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None:
        values = record.to_tub_record()
        if self.frames and frame is not None:
            values[IMAGE_KEY] = frame.rgb
            if self.depth and frame.depth is not None:
                values[DEPTH_KEY] = frame.depth
        self.writer.write(values)
        self.written += 1

    def close(self) -> None:
        self.writer.close()
