"""What the camera sources share: a live device read on a background thread that reopens
it when it is lost, and a recording played at its own pace on the injected clock.

The sources themselves: `camera:`, `stream:`, `gst:` (OpenCV, mac_runtime/camera_opencv.py)
and `realsense:` (pyrealsense2, mac_runtime/camera_realsense.py); docs/hardware.md says
which to use with which camera.

Live (`LiveSource`): the loop's `latest()` never waits for the device; it gets the newest
frame grabbed so far, its capture time taken on the injected clock as the grab returned (or
the device's own timestamp mapped onto that clock). When the device stops delivering (a
cable pulled, a stream server gone) the thread closes it and tries to open it again every
`RECONNECT_INTERVAL_S`; meanwhile the newest frame grows old and the loop sends neutral
(`stale_frame`); once the device is back, new frames flow again. `reconnects` counts it.

Recorded (`PacedSource`): frames are decoded ahead on a background thread, in order, and
frame k is released at `start + offset_k`, `start` being the first `latest()` call and
`offset_k` the frame's time in the recording (its own frame rate or timestamps) or `k / rate`
with `?rate=`. So a loop sees the recording as the camera delivered it, on the wall clock and
on a virtual one alike. After the last frame, `exhausted` is set (mac-run stops there, as
after a replay tub).
"""

from __future__ import annotations

import collections
import threading
import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from mac_runtime.background import background_thread
from mac_runtime.clock import Clock
from mac_runtime.errors import UserError
from mac_runtime.frame_prep import FramePreparer
from mac_runtime.messages import RgbdFrame
from mac_runtime.sources import FrameSource

FIRST_FRAME_TIMEOUT_S = 3.0  # start-up errors must show within 5 s
RECONNECT_INTERVAL_S = 0.5
WAKE_JITTER_NS = 500_000  # a recorded frame is served up to 0.5 ms early (as replay does)
DECODE_AHEAD = 8  # frames a recording is decoded ahead of the loop
RATE_RANGE_HZ = (0.1, 1000.0)  # ?rate= of a recording, as a replay tub's


@dataclass(frozen=True)
class Grab:
    """One frame from a device: images and, when the device has one, its own timestamp."""

    rgb: np.ndarray  # H x W x 3 uint8 RGB
    depth: np.ndarray | None = None  # H x W float32 metres
    capture_ns: int | None = None  # on the loop's clock; None: take it now


def freeze(rgb: np.ndarray, depth: np.ndarray | None) -> None:
    """Frames are shared with the loop: nobody may write into them."""
    rgb.flags.writeable = False
    if depth is not None:
        depth.flags.writeable = False


class LiveSource(FrameSource):
    """A device read on a background thread; subclasses open it and grab one frame."""

    reconnect_interval_s = RECONNECT_INTERVAL_S
    prepares_ahead = True

    def __init__(self, url: str, clock: Clock) -> None:
        super().__init__(url, clock)
        self._lock = threading.Lock()
        self._frame: RgbdFrame | None = None
        self._sequence = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._first_frame = threading.Event()
        self._device_open = False
        self.failure = ""  # why the device was last lost, for messages
        self.reconnects = 0
        self.dropped_frames = 0  # frames the device says it made that never reached us

    @property
    def frame_size(self) -> tuple[int, int]:
        if self._frame is None:
            raise RuntimeError(f"source {self.url}: frame size unknown before open()")
        return self._frame.height, self._frame.width

    @property
    def connected(self) -> bool:
        return self._device_open

    @abstractmethod
    def _start_device(self) -> None:
        """Open the device; UserError with a one-line reason if it cannot be."""

    @abstractmethod
    def _grab(self) -> Grab | None:
        """Block (briefly) until the device has a frame; None when the device is lost."""

    @abstractmethod
    def _stop_device(self) -> None: ...

    def _open(self) -> None:
        self._start_device()
        self._device_open = True
        self._stop.clear()
        self._thread = background_thread(self._reader, f"source {self.url}")
        self._thread.start()
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S
        while not self._first_frame.wait(0.02):
            if self._stop.is_set() or time.monotonic() >= deadline:  # lost before a frame
                break
        if not self._first_frame.is_set():
            self._shutdown_thread()
            reason = self.failure or f"no frame within {FIRST_FRAME_TIMEOUT_S:g} s"
            raise UserError(f"source {self.url}: {reason}; {self._first_frame_hint()}")

    def _first_frame_hint(self) -> str:
        return "check the cable and that no other program uses the camera"

    def _reader(self) -> None:
        while not self._stop.is_set():
            if not self._device_open and not self._reopen():
                continue
            try:
                grabbed = self._grab()
            except Exception as error:  # a driver error: the device is lost, not the run
                self.failure = f"{type(error).__name__}: {error}"
                grabbed = None
            if grabbed is None:
                self._lose_device()
                continue
            capture_ns = grabbed.capture_ns
            if capture_ns is None:
                capture_ns = self.clock.now_ns()
            freeze(grabbed.rgb, grabbed.depth)
            self._prepare(grabbed.rgb, grabbed.depth)
            frame = RgbdFrame(self._sequence, capture_ns, grabbed.rgb, grabbed.depth)
            self._sequence += 1
            with self._lock:
                self._frame = frame
            self._first_frame.set()

    def _lose_device(self) -> None:
        self.failure = self.failure or "the device stopped delivering frames"
        self._device_open = False
        try:
            self._stop_device()
        except Exception:  # closing a device that is gone may fail too
            pass
        if not self._first_frame.is_set():
            self._stop.set()  # at start-up: report it rather than retry

    def _reopen(self) -> bool:
        if self._stop.wait(self.reconnect_interval_s):
            return False
        try:
            self._start_device()
        except Exception as error:
            self.failure = str(error)
            return False
        self._device_open = True
        self.failure = ""
        self.reconnects += 1
        return True

    def _latest(self) -> RgbdFrame | None:
        with self._lock:
            return self._frame

    def _shutdown_thread(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        if self._device_open:
            self._device_open = False
            self._stop_device()

    def _close(self) -> None:
        self._shutdown_thread()


@dataclass(frozen=True)
class Recorded:
    """One frame of a recording: images and its time from the recording's first frame."""

    rgb: np.ndarray
    depth: np.ndarray | None
    offset_ns: int


class PacedSource(FrameSource):
    """A recording decoded ahead on a thread and released on the injected clock."""

    prepares_ahead = True
    serves_newest = False

    def __init__(self, url: str, clock: Clock, rate_hz: float | None = None) -> None:
        super().__init__(url, clock)
        if rate_hz is not None and not RATE_RANGE_HZ[0] <= rate_hz <= RATE_RANGE_HZ[1]:
            low, high = RATE_RANGE_HZ
            raise UserError(f"source URL {url!r}: rate={rate_hz:g} outside {low:g}-{high:g} Hz")
        self.rate_hz = rate_hz
        self.exhausted = False
        self._size: tuple[int, int] | None = None
        self._ready: collections.deque[tuple[int, Recorded]] = collections.deque()
        self._condition = threading.Condition()
        self._finished = False  # the reader has put the last frame
        self._stopping = False
        self._failure = ""
        self._thread: threading.Thread | None = None
        self._start_ns: int | None = None
        self._frame: RgbdFrame | None = None
        self._count = 0  # frames read from the recording so far

    @property
    def frame_size(self) -> tuple[int, int]:
        if self._size is None:
            raise RuntimeError(f"source {self.url}: frame size unknown before open()")
        return self._size

    @abstractmethod
    def _open_recording(self) -> None:
        """Open the file; UserError with a one-line reason if it cannot be."""

    @abstractmethod
    def _read_next(self) -> Recorded | None:
        """The next frame in order, or None at the end of the recording."""

    @abstractmethod
    def _close_recording(self) -> None: ...

    def _open(self) -> None:
        self._open_recording()
        try:
            first = self._read_next()
        except Exception:
            self._close_recording()
            raise
        if first is None:
            self._close_recording()
            raise UserError(f"source {self.url}: the recording has no frames")
        self._size = (int(first.rgb.shape[0]), int(first.rgb.shape[1]))
        self._ready.clear()
        self._put(first)
        self._finished = self._stopping = False
        self._start_ns, self._frame, self.exhausted = None, None, False
        self._thread = background_thread(self._reader, f"source {self.url}")
        self._thread.start()

    def _put(self, recorded: Recorded) -> None:
        if self.rate_hz is not None:
            recorded = Recorded(
                recorded.rgb, recorded.depth, round(self._count * 1e9 / self.rate_hz)
            )
        freeze(recorded.rgb, recorded.depth)
        with self._condition:
            self._ready.append((self._count, recorded))
            self._condition.notify_all()
        self._count += 1

    def _reader(self) -> None:
        while True:
            with self._condition:
                while len(self._ready) >= DECODE_AHEAD and not self._stopping:
                    self._condition.wait()
                if self._stopping:
                    return
            try:
                recorded = self._read_next()
            except Exception as error:  # a damaged file ends the recording where it breaks
                self._failure = f"{type(error).__name__}: {error}"
                recorded = None
            if recorded is None:
                with self._condition:
                    self._finished = True
                    self._condition.notify_all()
                return
            self._prepare(recorded.rgb, recorded.depth)
            self._put(recorded)

    def wait_decoded(self, timeout_s: float) -> bool:
        """Wait until the next frame is decoded or the recording has ended, so that what
        `latest()` returns depends on the clock alone (tests, lockstep runs)."""

        def decoded() -> bool:
            if self._finished or self._stopping or len(self._ready) >= DECODE_AHEAD:
                return True
            if not self._ready:
                return False
            if self._start_ns is None:
                return True  # only the first frame is due at the first request
            # Every frame due now is decoded once one that is not due yet is.
            newest_due_ns = self._start_ns + self._ready[-1][1].offset_ns
            return newest_due_ns > self.clock.now_ns() + WAKE_JITTER_NS

        with self._condition:
            return self._condition.wait_for(decoded, timeout_s)

    def _latest(self) -> RgbdFrame | None:
        now = self.clock.now_ns()
        if self._start_ns is None:
            self._start_ns = now
        newest: tuple[int, Recorded] | None = None
        with self._condition:
            while self._ready and self._start_ns + self._ready[0][1].offset_ns <= (
                now + WAKE_JITTER_NS
            ):
                newest = self._ready.popleft()
            if newest is not None:
                self._condition.notify_all()
            if self._finished and not self._ready:
                self.exhausted = True  # the last frame: nothing new will come
        if newest is not None:
            index, recorded = newest
            self._frame = RgbdFrame(
                sequence=index,
                capture_ns=min(self._start_ns + recorded.offset_ns, now),  # never ahead
                rgb=recorded.rgb,
                depth=recorded.depth,
            )
        return self._frame

    def _close(self) -> None:
        with self._condition:
            self._stopping = True
            self._condition.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        self._close_recording()


class DeviceOrRecording(FrameSource):
    """One URL scheme for a live device and for a recording of one (`camera:0` and
    `camera:drive.mp4`): the scheme's class picks one of two sources and passes through."""

    def __init__(self, url: str, clock: Clock, chosen: FrameSource) -> None:
        super().__init__(url, clock)
        self.chosen = chosen

    @property
    def has_depth(self) -> bool:  # type: ignore[override]
        return self.chosen.has_depth

    @property
    def frame_size(self) -> tuple[int, int]:
        return self.chosen.frame_size

    @property
    def exhausted(self) -> bool | None:
        """Like a replay's for a recording; None for a live device (it never ends)."""
        return getattr(self.chosen, "exhausted", None)

    def __getattr__(self, name: str) -> Any:  # counters of the chosen source (reconnects, ...)
        if name == "chosen":
            raise AttributeError(name)
        return getattr(self.chosen, name)

    def set_preparer(self, preparer: FramePreparer | None) -> None:
        self.chosen.set_preparer(preparer)

    def _open(self) -> None:
        self.chosen.open()

    def _latest(self) -> RgbdFrame | None:
        return self.chosen.latest()

    def _close(self) -> None:
        self.chosen.close()
