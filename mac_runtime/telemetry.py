"""Per-tick records of the control loop, and where they go.

Two tubs take the same keys (docs/manual_driving.md, "Keys"), both written off the control
thread by one `mac_runtime.tub_writer.TickWriter` (one queue policy, one set of drop
counters):

- `TubTelemetry` (`--telemetry DIR`): every tick, camera frames optional (`frames=True`);
- `RecordingTub` (`--record DIR`): the training tub, only while recording is on, always with
  the camera frames, a new session at each start of recording, erase-last-N as soft deletes.

Keys, with DonkeyCar's meanings: `user/angle`, `user/throttle` (the human's input after
`max_throttle`, before the mode merge and the governor; 0 when no human holds the stick),
`user/mode`; `pilot/angle`, `pilot/throttle` (the pilot's own output, absent when it did not
run, null when not finite); `command/angle`, `command/throttle` (what was sent, after the
governor); the loop's own `loop/...` and `safety/reason`.

`MemoryTelemetry` keeps the records in a list (tests, the SIL harness).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from mac_runtime.messages import Command, RgbdFrame
from mac_runtime.tub import DEPTH_KEY, IMAGE_KEY
from mac_runtime.tub_writer import DEFAULT_QUEUE_TICKS, TickWriter, TubSink

# key -> DonkeyCar tub type
TELEMETRY_KEYS: dict[str, str] = {
    "user/angle": "float",
    "user/throttle": "float",
    "user/mode": "str",
    "pilot/angle": "float",
    "pilot/throttle": "float",
    "command/angle": "float",
    "command/throttle": "float",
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
    "loop/dropped_frames": "int",
    "loop/dropped_records": "int",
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
    raw_steering: float | None = None  # the pilot's output; None: it did not run
    raw_throttle: float | None = None
    mode: str = "local"  # the drive mode (DonkeyCar's user/mode)
    user_steering: float = 0.0  # the human's input after max_throttle
    user_throttle: float = 0.0
    dropped_frames: int = 0  # by the tub writer so far (frames, then whole records)
    dropped_records: int = 0

    def to_tub_record(self) -> dict[str, Any]:
        values: dict[str, Any] = {
            "user/angle": self.user_steering,
            "user/throttle": self.user_throttle,
            "user/mode": self.mode,
            "command/angle": self.command.steering,
            "command/throttle": self.command.throttle,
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
            "loop/dropped_frames": self.dropped_frames,
            "loop/dropped_records": self.dropped_records,
            "safety/reason": self.command.reason.value,
        }
        if self.raw_steering is not None or self.raw_throttle is not None:
            # JSON has no NaN: a non-finite output is recorded as null (safety/reason: nan).
            values["pilot/angle"] = _finite_or_none(self.raw_steering)
            values["pilot/throttle"] = _finite_or_none(self.raw_throttle)
        return values


def _finite_or_none(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


class Telemetry(ABC):
    """Where tick records go. `record` is called once per tick, after the command is sent."""

    @abstractmethod
    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None: ...

    @property
    def failure(self) -> str | None:
        """One line when the records can no longer be written (the loop stops then)."""
        return None

    @property
    def writer(self) -> TickWriter | None:
        """The tub writer behind it, for its drop counters; None for none."""
        return None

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


def _tub_keys(frames: bool, depth: bool) -> dict[str, str]:
    keys = dict(TELEMETRY_KEYS)
    if frames:
        keys[IMAGE_KEY] = "image_array"
        if depth:
            keys[DEPTH_KEY] = "depth_array"
    return keys


def _tub_values(record: TickRecord, frame: RgbdFrame | None, depth: bool) -> dict[str, Any]:
    """The tub record of a tick, with the frame's images when `frame` is given (built on
    the tub writer's thread)."""
    values = record.to_tub_record()
    if frame is not None:
        values[IMAGE_KEY] = frame.rgb
        if depth and frame.depth is not None:
            values[DEPTH_KEY] = frame.depth
    return values


class _TubTarget(Telemetry):
    """A tub fed through a TickWriter: shared (`writer=`, closed by whoever made it) or its
    own (closed with this)."""

    def __init__(
        self,
        path: str | Path,
        frames: bool,
        depth: bool,
        metadata: dict[str, Any] | None,
        writer: TickWriter | None,
        queue_ticks: int,
        wait_when_full: bool = False,
        frames_required: bool = False,
    ) -> None:
        self.frames = frames
        self.depth = frames and depth
        self.path = Path(path)
        self._owns_writer = writer is None
        self._writer = TickWriter(queue_ticks, wait_when_full) if writer is None else writer
        keys = _tub_keys(frames, self.depth)
        self.sink: TubSink = self._writer.add(
            self.path, list(keys), list(keys.values()), metadata, frames_required
        )
        self.written = 0

    @property
    def writer(self) -> TickWriter:
        return self._writer

    @property
    def failure(self) -> str | None:
        return self._writer.failure

    def _submit(self, record: TickRecord, frame: RgbdFrame | None) -> None:
        # The loop's thread only counts the frames; the writer builds the keys.
        frame = frame if self.frames else None
        frames = 0
        if frame is not None:
            frames = 1 + (self.depth and frame.depth is not None)
        if (
            self.sink.submit_later(partial(_tub_values, record, frame, self.depth), frames)
            is not None
        ):
            self.written += 1

    def close(self) -> None:
        if self._owns_writer:
            self._writer.close()


class TubTelemetry(_TubTarget):
    """One tub v2 record per tick (new tub, or appended to an existing one as a new
    session). With `frames`, the RGB frame (and depth, if `depth`) of the tick goes along."""

    def __init__(
        self,
        path: str | Path,
        frames: bool = False,
        depth: bool = False,
        metadata: dict[str, Any] | None = None,
        writer: TickWriter | None = None,
        queue_ticks: int = DEFAULT_QUEUE_TICKS,
        wait_when_full: bool = False,
    ) -> None:
        """`wait_when_full`: for lockstep simulation (mac_runtime.tub_writer)."""
        super().__init__(path, frames, depth, metadata, writer, queue_ticks, wait_when_full)

    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None:
        self._submit(record, frame)


class RecordingTub(_TubTarget):
    """The training tub: the loop calls `record` only while recording is on, `start` at
    each start of recording, `erase` for the pad's erase-last-N."""

    def __init__(
        self,
        path: str | Path,
        depth: bool = False,
        metadata: dict[str, Any] | None = None,
        writer: TickWriter | None = None,
        queue_ticks: int = DEFAULT_QUEUE_TICKS,
    ) -> None:
        # A training sample needs its image (and depth): a tick without them is a gap.
        super().__init__(path, True, depth, metadata, writer, queue_ticks, frames_required=True)

    @property
    def records(self) -> int:
        """Live records in the tub (after soft deletes), for the page."""
        return self.sink.records

    def start(self) -> None:
        self.sink.new_session()

    def erase(self, count: int) -> int:
        return self.sink.erase_last(count)

    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None:
        self._submit(record, frame)
