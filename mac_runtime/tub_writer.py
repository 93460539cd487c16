"""Tub records written off the control thread: one bounded queue, one writer thread, for
every tub of a run (telemetry and the recording tub), so the loop never waits on JPEG/PNG
encoding, the disk or a flush.

The loop calls `TubSink.submit(values)` once per tick per tub; it returns at once. Values
are the record's keys; image keys (`cam/image_array`, `cam/depth_array`) hold the frame's
numpy arrays, which the writer thread encodes (sources hand out a new array per frame and
never write into one they have handed out). `TubSink.submit_later(make_values, frames)`
does the same with the dictionary built on the writer thread too: the loop's telemetry
hands over its typed tick record, and building the record's keys off the control thread
takes that cost off the tick.

Hand-over: the loop appends to a deque and does not wake the writer; the writer looks
every `POLL_S` (less than a 20 Hz period) and writes what has come. Waking a sleeping
thread is a system call, on a VM an inter-processor interrupt, and cost the tick about as
much as building the record (docs/runtime.md).

Queue policy (`queue_ticks`, default 40 = 2 s at 20 Hz; `[telemetry] queue_ticks`):

- The queue holds at most `queue_ticks` ticks of records (per tub).
- A record's frames go along only while fewer than half of those are waiting: a stalled or
  slow disk first loses frames (counted in `dropped_frames`), since a frame costs about a
  hundred times a record line to encode and write, and a writer relieved of them catches
  up.
- When the whole queue is waiting (the disk stalled for `queue_ticks` ticks), the record
  itself is dropped (counted in `dropped_records`). Its `_index` is still used up: the
  writer puts a bare placeholder line (no keys but `_index`, `_session_id`,
  `_timestamp_ms`) in its place and soft-deletes it, so every reader (ours, DonkeyCar's,
  which counts lines) sees a gap there and no training window spans the loss.
- A tub added with `frames_required` (the training tub) never holds a record without its
  frames: a sample with no image cannot be trained on, and `mac-train` refuses a tub with
  one. Where another tub would lose the frames, it loses the whole record, and a record
  submitted without every frame (no camera frame yet, a source that dropped the depth) is
  left out the same way: a gap in `_index`, as above.
- `kill -9` loses at most the records still queued: `queue_ticks` ticks.
- `queue_ticks = 0` writes through on the caller's thread, as before this writer existed.
- `wait_when_full=True` (lockstep simulation, whose clock is not the wall clock's): a full
  queue makes `submit` wait for room instead of dropping anything; waiting only slows the
  simulation, where dropping would lose data for no reason.

A write that fails (a full disk, a vanished USB stick) stops the writer: `failure` says so
in one line, the loop sends neutral and exits with that error. Each record line is flushed
when written and images are written before the line naming them, so the tub stays readable
up to its last complete record (`mac_runtime.tub`).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mac_runtime.background import background_thread
from mac_runtime.controller import ERASE_MAX
from mac_runtime.tub import TubWriter
from mac_runtime.tub_files import TubError

DEFAULT_QUEUE_TICKS = 40  # 2 s at DonkeyCar's 20 Hz
FRAME_TYPES = ("image_array", "depth_array")
CLOSE_TIMEOUT_S = 60.0  # draining a full queue of frames on a slow SD card
WAIT_STEP_S = 0.0005  # with wait_when_full: how often a full queue is looked at again
POLL_S = 0.02  # how often the writer looks for records: within one 20 Hz period

Values = dict[str, Any]


class TubWriteFailed(Exception):
    """A tub can no longer be written; the message is the writer's one-line `failure`."""


class TubSink:
    """The loop's handle on one tub. Loop-thread methods: `submit`, `new_session`,
    `erase_last`; the writer thread owns the `TubWriter`."""

    def __init__(self, owner: TickWriter, writer: TubWriter, frames_required: bool = False) -> None:
        self.owner = owner
        self.writer = writer
        self.frames_required = frames_required  # a record without all its frames is a gap
        self.path = writer.path
        self.frame_keys = tuple(
            key
            for key, kind in zip(writer.inputs, writer.types, strict=True)
            if kind in FRAME_TYPES
        )
        self.next_index = writer.current_index  # assigned at submit, on the loop thread
        deleted = writer.deleted_indexes
        self.records = writer.current_index - len(deleted)  # live records, for the page
        # The last live indexes, so erase-last-N deletes exactly what was recorded.
        start = max(0, writer.current_index - ERASE_MAX)
        self._recent: collections.deque[int] = collections.deque(
            (index for index in range(start, writer.current_index) if index not in deleted),
            maxlen=ERASE_MAX,
        )
        self._session_fresh = True  # the writer's first session has no records yet

    def submit(self, values: Values, timestamp_ms: int | None = None) -> int | None:
        """Queue one record; never blocks. Returns its `_index`, or None when it was dropped
        (its index is skipped)."""
        frames = sum(1 for key in self.frame_keys if values.get(key) is not None)
        return self.owner._submit(self, lambda: values, frames, timestamp_ms)

    def submit_later(
        self, make_values: Callable[[], Values], frames: int, timestamp_ms: int | None = None
    ) -> int | None:
        """As `submit`, with the record's values built by `make_values()` on the writer
        thread; `frames`: how many of this tub's frame keys they will hold (for the queue
        policy, decided now). `make_values` must only read what does not change (a frozen
        record, the frame's arrays)."""
        return self.owner._submit(self, make_values, frames, timestamp_ms)

    def new_session(self) -> None:
        """Records from now on carry a new `_session_id` (a start of recording). The tub's
        first session, opened with it, is used by the first call if nothing was written."""
        if self._session_fresh:
            self._session_fresh = False
            return
        self.owner._control(self, "session", None)

    def erase_last(self, count: int) -> int:
        """Soft-delete the last `count` live records (DonkeyCar's erase-last-N); returns
        how many were deleted."""
        indexes = [self._recent.pop() for _ in range(min(count, len(self._recent)))]
        if indexes:
            self.records -= len(indexes)
            self.owner._control(self, "delete", indexes)
        return len(indexes)


class TickWriter:
    """One writer thread and one bounded queue for the tubs of a run. `add` the tubs (on
    the loop's thread, before the first tick, so a bad path fails at start-up), then
    `submit` through their sinks, `close()` at the end (drains the queue)."""

    def __init__(
        self, queue_ticks: int = DEFAULT_QUEUE_TICKS, wait_when_full: bool = False
    ) -> None:
        if isinstance(queue_ticks, bool) or not isinstance(queue_ticks, int) or queue_ticks < 0:
            raise ValueError(f"queue_ticks: {queue_ticks!r}; need an integer >= 0")
        self.queue_ticks = queue_ticks
        self.wait_when_full = wait_when_full
        self.sinks: list[TubSink] = []
        self.dropped_frames = 0  # loop thread only
        self.dropped_records = 0
        self._submitted = 0  # records queued (loop thread)
        self._completed = 0  # records done (writer thread)
        # The loop appends, the writer pops (deque operations are atomic); `_closing` ends
        # the writer's wait when the run ends.
        self._queue: collections.deque[tuple[str, TubSink, Any]] = collections.deque()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._failure: str | None = None
        self._closed = False

    # --- set-up ---------------------------------------------------------------------------
    def add(
        self,
        path: str | Path,
        inputs: list[str],
        types: list[str],
        metadata: dict[str, Any] | None = None,
        frames_required: bool = False,
    ) -> TubSink:
        """Open (or create) a tub; raises the tub's one-line error if it cannot.
        `frames_required`: see the module docstring (the training tub)."""
        if self._thread is not None:
            raise RuntimeError("add every tub before the first submit")
        folder = Path(path).resolve()
        for other in self.sinks:
            if Path(other.path).resolve() == folder:
                # Two writers on one folder would interleave their lines and overwrite each
                # other's manifest: refuse before either writes.
                raise TubError(
                    f"{path}: already written by this run as {other.path}; give --record "
                    "and --telemetry different folders"
                )
        sink = TubSink(self, TubWriter(path, inputs, types, metadata=metadata), frames_required)
        self.sinks.append(sink)
        return sink

    @property
    def failure(self) -> str | None:
        """One line saying why writing stopped; None while all is well."""
        return self._failure

    @property
    def pending(self) -> int:
        return self._submitted - self._completed

    @property
    def capacity(self) -> int:
        return self.queue_ticks * max(1, len(self.sinks))

    # --- the loop's side ------------------------------------------------------------------
    def _submit(
        self,
        sink: TubSink,
        make_values: Callable[[], Values],
        frames: int,
        timestamp_ms: int | None,
    ) -> int | None:
        if self._closed:
            raise RuntimeError("submit after close()")
        index = sink.next_index
        sink.next_index += 1
        stamp = int(time.time() * 1000) if timestamp_ms is None else timestamp_ms
        if sink.frames_required and frames < len(sink.frame_keys):
            return None  # no sample without its image: a gap, not a drop (nothing was lost)
        if self._failure is not None:
            self.dropped_records += 1
            self.dropped_frames += frames
            return None
        if self.queue_ticks == 0:
            self._write_record(sink, index, make_values, True, stamp)
            return None if self._failure is not None else self._accepted(sink, index)
        pending = self.pending
        if self.wait_when_full:
            while pending >= self.capacity and self._failure is None:
                time.sleep(WAIT_STEP_S)
                pending = self.pending
            pending = 0  # room made: keep the frames too
        if pending >= self.capacity:
            self.dropped_records += 1
            self.dropped_frames += frames
            return None
        with_frames = True
        if frames and pending >= max(1, self.capacity // 2):
            if sink.frames_required:
                self.dropped_records += 1
                self.dropped_frames += frames
                return None
            with_frames = False  # the writer leaves them out
            self.dropped_frames += frames
        self._start()
        self._submitted += 1
        self._queue.append(("record", sink, (index, make_values, with_frames, stamp)))
        return self._accepted(sink, index)

    @staticmethod
    def _accepted(sink: TubSink, index: int) -> int:
        sink.records += 1
        sink._recent.append(index)
        sink._session_fresh = False
        return index

    def _control(self, sink: TubSink, operation: str, argument: Any) -> None:
        """Sessions and deletes are never dropped: they are tiny and order matters."""
        if self.queue_ticks == 0:
            self._run_control(sink, operation, argument)
            return
        self._start()
        self._queue.append((operation, sink, argument))

    def _start(self) -> None:
        if self._thread is None:
            self._thread = background_thread(self._run, "tub writer")
            self._thread.start()

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Write what is queued, fill trailing skipped indexes, close the tubs. Never
        raises for a failed write: `failure` says what went wrong."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._closing.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive() and self._failure is None:
                self._failure = (
                    f"tub writer: still writing after {timeout_s:g} s (disk stalled?); the "
                    "tubs hold what was written so far"
                )
                return
        for sink in self.sinks:
            if self._failure is None:
                self._guard(sink, sink.next_index, lambda s=sink: self._fill_gap(s, s.next_index))
            try:
                sink.writer.close()
            except OSError:
                pass  # the failure already says why; the tub is readable as it is

    # --- the writer thread ----------------------------------------------------------------
    def _run(self) -> None:
        while True:
            # Read before draining: what close() found queued is all written.
            closing = self._closing.is_set()
            while self._queue:
                operation, sink, argument = self._queue.popleft()
                if operation == "record":
                    if self._failure is None:
                        index, make_values, with_frames, stamp = argument
                        self._write_record(sink, index, make_values, with_frames, stamp)
                    self._completed += 1
                elif self._failure is None:
                    self._run_control(sink, operation, argument)
            if closing:
                return
            self._closing.wait(POLL_S)

    def _write_record(
        self,
        sink: TubSink,
        index: int,
        make_values: Callable[[], Values],
        with_frames: bool,
        stamp: int,
    ) -> None:
        def write() -> None:
            record = make_values()
            if not with_frames:
                record = {key: value for key, value in record.items() if key not in sink.frame_keys}
            self._fill_gap(sink, index)
            sink.writer.write(record, timestamp_ms=stamp)

        self._guard(sink, index, write)

    @staticmethod
    def _fill_gap(sink: TubSink, index: int) -> None:
        """Placeholders for dropped records before `index`, soft-deleted (module docstring)."""
        writer = sink.writer
        skipped = list(range(writer.current_index, index))
        if not skipped:
            return
        for _ in skipped:
            writer.write({})
        writer.delete_many(skipped)

    def _run_control(self, sink: TubSink, operation: str, argument: Any) -> None:
        if operation == "session":
            self._guard(sink, sink.writer.current_index, sink.writer.new_session)
        elif operation == "delete":
            self._guard(sink, argument[0], lambda: sink.writer.delete_many(argument))

    def _guard(self, sink: TubSink, index: int, action: Any) -> None:
        try:
            action()
        except Exception as error:  # noqa: BLE001 - any failure stops the writer, said in one line
            reason = getattr(error, "strerror", None) or str(error) or type(error).__name__
            self._failure = (
                f"{sink.path}: writing record {index} failed ({reason}); the tub is readable "
                "up to its last complete record; free disk space or record elsewhere"
            )
