"""`replay:TUB[?rate=HZ&loop=BOOL&preload=BOOL]`: a recorded tub played back as a camera.

The tub's records (deleted ones skipped) become frames at a fixed `rate` (default 20 Hz,
the rate tubs are recorded at), on the injected clock, starting at the first `latest()`
call: frame i is available from `start + i / rate` and carries that time as its capture
time. So a loop at the same rate sees each record once, in lockstep on a virtual clock and
in real time on the wall clock alike. Once it has served the last record it sets `exhausted`
(mac-run stops there) and keeps returning that record, which goes stale (neutral) if the
loop runs on; with `loop` it starts over instead (sequence numbers keep counting).

Decoding (JPEG and 16-bit PNG, about a millisecond a frame) happens on a decoder thread,
as a camera grabs on its own, up to `DECODE_AHEAD` records ahead of the one last served, so
the loop thread only picks a decoded frame up. What is served stays a function of the clock
alone: the frame for a position is always that position's record, decoded before it is
served (the loop waits for it, or decodes it itself when the decoder is busy elsewhere, e.g.
after the clock jumped ahead). With `preload` every record is decoded at open instead
(benchmarks: then `latest()` costs nothing and no thread runs).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mac_runtime.background import background_thread
from mac_runtime.clock import Clock
from mac_runtime.errors import UserError
from mac_runtime.messages import RgbdFrame
from mac_runtime.sources import FrameSource
from mac_runtime.tub import DEPTH_KEY, IMAGE_KEY, TubReader
from mac_runtime.urls import parse_options, with_body_relative_to

DEFAULT_RATE_HZ = 20.0  # DonkeyCar records at DRIVE_LOOP_HZ = 20
# One frame per 10 s up to the loop's own limit (LoopConfig.rate_hz <= 1000): beyond
# these the frame period is 0 ns or overflows.
MIN_RATE_HZ = 0.1
MAX_RATE_HZ = 1000.0


WAKE_JITTER_NS = 500_000  # 0.5 ms, well below any frame period
DECODE_AHEAD = 8  # records decoded ahead of the loop (0.4 s at 20 Hz), as camera_sources
Decoded = tuple[np.ndarray, "np.ndarray | None"]


class ReplaySource(FrameSource):
    serves_newest = False  # every position's record, in order

    def __init__(self, url: str, clock: Clock) -> None:
        super().__init__(url, clock)
        body, options = parse_options(url, {"rate": float, "loop": bool, "preload": bool})
        if not body:
            raise UserError(f"source URL {url!r}: expected replay:PATH_TO_TUB")
        self.path = Path(body)
        self.rate_hz = options.get("rate", DEFAULT_RATE_HZ)
        if not MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ:  # also NaN and inf
            raise UserError(
                f"source URL {url!r}: rate must be > 0, within {MIN_RATE_HZ:g}-"
                f"{MAX_RATE_HZ:g} Hz (frames per second), not {self.rate_hz:g}"
            )
        self.loop = options.get("loop", False)
        self.preload = options.get("preload", False)
        self.prepares_ahead = not self.preload  # the decoder thread prepares each record
        self.period_ns = round(1e9 / self.rate_hz)
        self.has_depth = False
        self.exhausted = False
        self._reader: TubReader | None = None
        self._records: list[dict] = []
        self._decoded: list[tuple[np.ndarray, np.ndarray | None]] = []
        self._size: tuple[int, int] | None = None
        self._start_ns: int | None = None
        self._frame: RgbdFrame | None = None
        # The decoder thread's hand-over, all under `_condition`: decoded records by
        # position, the first position the loop will ask for next, the one being decoded.
        self._condition = threading.Condition()
        self._ahead: dict[int, Decoded | BaseException] = {}
        self._next_position = 0
        self._decoding: int | None = None
        self._stopping = False
        self._thread: threading.Thread | None = None

    @classmethod
    def url_relative_to(cls, url: str, folder: Path) -> str:
        """A relative tub path in a car.toml is in car.toml's folder."""
        return with_body_relative_to(url, folder)

    def __len__(self) -> int:
        return len(self._records)

    @property
    def frame_size(self) -> tuple[int, int]:
        if self._size is None:
            raise RuntimeError(f"source {self.url}: frame size unknown before open()")
        return self._size

    def _open(self) -> None:
        if not self.path.is_dir():
            raise UserError(f"source {self.url}: {self.path} is not a folder (a tub)")
        reader = TubReader(self.path)
        records = [record for record in reader.records() if IMAGE_KEY in record]
        if not records:
            raise UserError(f"source {self.url}: the tub has no records with {IMAGE_KEY!r}")
        self._reader = reader
        self._records = records
        self.has_depth = all(DEPTH_KEY in record for record in records)
        first_rgb, first_depth = self._decode(0)
        self._size = (int(first_rgb.shape[0]), int(first_rgb.shape[1]))
        if self.preload:
            self._decoded = [
                self._decode(index)
                for index in tqdm(
                    range(len(records)),
                    desc="decoding tub",
                    unit="frame",
                    leave=False,
                    disable=len(records) < 500,
                )
            ]
        self._start_ns = None
        self._frame = None
        self.exhausted = False
        if not self.preload:
            self._ahead = {0: (first_rgb, first_depth)}
            self._next_position, self._decoding, self._stopping = 0, None, False
            self._thread = background_thread(self._decode_ahead, f"source {self.url}")
            self._thread.start()

    def _close(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            with self._condition:
                self._stopping = True
                self._condition.notify_all()
            thread.join(timeout=3.0)
        self._ahead = {}

    def _last_position(self) -> int | None:
        """The last position there is (None: it loops on for ever)."""
        return None if self.loop else len(self._records) - 1

    def _wanted(self) -> int | None:
        """The first position in the decode-ahead window that is not decoded (or None).
        Called with `_condition` held; drops what the loop has gone past."""
        for position in [p for p in self._ahead if p < self._next_position]:
            del self._ahead[position]
        last = self._last_position()
        for position in range(self._next_position, self._next_position + DECODE_AHEAD):
            if last is not None and position > last:
                return None
            if position not in self._ahead:
                return position
        return None

    def _decode_ahead(self) -> None:
        """The decoder thread: keep the next DECODE_AHEAD positions decoded."""
        while True:
            with self._condition:
                while not self._stopping and (position := self._wanted()) is None:
                    self._condition.wait()
                if self._stopping:
                    return
                self._decoding = position
            try:
                decoded: Decoded | BaseException = self._decode(position % len(self._records))
                self._prepare(*decoded)
            except Exception as error:  # raised on the loop thread, when it is served
                decoded = error
            with self._condition:
                self._decoding = None
                if position >= self._next_position:
                    self._ahead[position] = decoded
                self._condition.notify_all()

    def wait_decoded(self, timeout_s: float) -> bool:
        """Wait until the decoder has filled its window ahead of the loop (or reached the end
        of the tub); False on timeout. Serving never depends on it, it only makes the cost of
        `latest()` predictable (tests, benchmarks)."""
        if self.preload or self._thread is None:
            return True
        with self._condition:
            return self._condition.wait_for(lambda: self._wanted() is None, timeout_s)

    def _take(self, position: int) -> Decoded:
        """The decoded record for `position`: from the decoder (waiting if it is decoding
        exactly this one), else decoded here. Then the decoder moves on past it."""
        if self.preload:
            return self._decoded[position % len(self._records)]
        with self._condition:
            self._next_position = max(self._next_position, position)
            while position not in self._ahead and self._decoding == position:
                self._condition.wait()
            decoded = self._ahead.pop(position, None)
            self._next_position = max(self._next_position, position + 1)
            self._condition.notify_all()
        if decoded is None:
            decoded = self._decode(position % len(self._records))
        if isinstance(decoded, BaseException):
            raise decoded
        return decoded

    def _decode(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        assert self._reader is not None
        record = self._records[index]
        rgb = self._reader.image(record)
        depth = self._reader.depth(record) if self.has_depth else None
        if (rgb.shape[0], rgb.shape[1]) != (self._size or rgb.shape[:2]):
            raise UserError(
                f"source {self.url}: record {record.get('_index')} is {rgb.shape[0]}x"
                f"{rgb.shape[1]}, the first is {self._size[0]}x{self._size[1]}"  # type: ignore[index]
            )
        rgb.flags.writeable = False
        if depth is not None:
            depth.flags.writeable = False
        return rgb, depth

    def _latest(self) -> RgbdFrame | None:
        now = self.clock.now_ns()
        if self._start_ns is None:
            self._start_ns = now
        # The clock is anchored at the first request, which a loop makes a little late (its
        # first tick runs cold code); a later tick that wakes those microseconds earlier
        # would get the previous record again and the tub would take a tick more to play.
        # So a record is served up to WAKE_JITTER_NS before it is due.
        position = (now - self._start_ns + WAKE_JITTER_NS) // self.period_ns
        count = len(self._records)
        if not self.loop and position >= count - 1:
            self.exhausted = True  # the last frame: nothing new will come
            position = count - 1
        if self._frame is not None and self._frame.sequence == position:
            return self._frame
        rgb, depth = self._take(position)
        self._frame = RgbdFrame(
            sequence=position,
            capture_ns=min(self._start_ns + position * self.period_ns, now),  # never ahead
            rgb=rgb,
            depth=depth,
        )
        return self._frame
