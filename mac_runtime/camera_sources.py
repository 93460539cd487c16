"""Camera frame sources: `camera:INDEX` (OpenCV, RGB only) and `realsense:[SERIAL]`
(Intel RealSense through the optional `pyrealsense2`, depth aligned to colour).

Both read the device on a background thread, as camera drivers do: the loop's `latest()`
never waits for the device, it gets the newest frame grabbed so far with the capture time
taken on the injected clock as the grab returned.

URL options (query string), both sources: `width`, `height`, `fps` (ask the device for a
mode; what it delivers is what `frame_size` reports).
"""

from __future__ import annotations

import sys
import threading
from abc import abstractmethod
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

import cv2
import numpy as np

from mac_runtime.clock import Clock
from mac_runtime.errors import UserError
from mac_runtime.messages import RgbdFrame
from mac_runtime.sources import FrameSource

FIRST_FRAME_TIMEOUT_S = 3.0  # start-up errors must show within 5 s
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def parse_options(url: str, allowed: dict[str, type]) -> tuple[str, dict[str, Any]]:
    """`scheme:BODY?key=value&...` -> (BODY, {key: typed value}); unknown keys refused."""
    _, _, rest = url.partition(":")
    body, _, query = rest.partition("?")
    options: dict[str, Any] = {}
    for key, text in parse_qsl(query, keep_blank_values=True):
        if key not in allowed:
            raise UserError(
                f"source URL {url!r}: unknown option {key!r}; allowed: {', '.join(sorted(allowed))}"
            )
        kind = allowed[key]
        try:
            if kind is bool:
                if text.lower() not in _TRUE | _FALSE:
                    raise ValueError(text)
                options[key] = text.lower() in _TRUE
            else:
                options[key] = kind(text)
        except ValueError:
            raise UserError(
                f"source URL {url!r}: option {key}={text!r} is not a valid {kind.__name__}"
            ) from None
    return body, options


class _ThreadedSource(FrameSource):
    """A device read on a background thread; subclasses open it and grab one frame."""

    def __init__(self, url: str, clock: Clock) -> None:
        super().__init__(url, clock)
        self._lock = threading.Lock()
        self._frame: RgbdFrame | None = None
        self._sequence = 0
        self._running = False
        self._thread: threading.Thread | None = None
        self._first_frame = threading.Event()
        self._failure: str | None = None

    @property
    def frame_size(self) -> tuple[int, int]:
        if self._frame is None:
            raise RuntimeError(f"source {self.url}: frame size unknown before open()")
        return self._frame.height, self._frame.width

    @abstractmethod
    def _start_device(self) -> None: ...

    @abstractmethod
    def _grab(self) -> tuple[np.ndarray, np.ndarray | None] | None:
        """Block until the device has a frame; (rgb, depth) or None when it gave none."""

    @abstractmethod
    def _stop_device(self) -> None: ...

    def _open(self) -> None:
        self._start_device()
        self._running = True
        self._thread = threading.Thread(target=self._reader, name=f"source {self.url}", daemon=True)
        self._thread.start()
        if not self._first_frame.wait(FIRST_FRAME_TIMEOUT_S):
            self._shutdown_thread()
            reason = self._failure or f"no frame within {FIRST_FRAME_TIMEOUT_S:g} s"
            raise UserError(
                f"source {self.url}: {reason}; check the cable and that no other "
                "program uses the camera"
            )

    def _reader(self) -> None:
        while self._running:
            try:
                grabbed = self._grab()
            except Exception as error:  # a driver error ends the stream; the loop sees stale
                self._failure = f"{type(error).__name__}: {error}"
                break
            if grabbed is None:
                continue
            rgb, depth = grabbed
            capture_ns = self.clock.now_ns()
            rgb.flags.writeable = False
            if depth is not None:
                depth.flags.writeable = False
            frame = RgbdFrame(self._sequence, capture_ns, rgb, depth)
            self._sequence += 1
            with self._lock:
                self._frame = frame
            self._first_frame.set()

    def _latest(self) -> RgbdFrame | None:
        with self._lock:
            return self._frame

    def _shutdown_thread(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._stop_device()

    def _close(self) -> None:
        self._shutdown_thread()


class CameraSource(_ThreadedSource):
    """`camera:INDEX[?width=W&height=H&fps=F]`: a V4L2/USB/CSI camera through OpenCV. RGB only."""

    has_depth = False

    def __init__(self, url: str, clock: Clock) -> None:
        super().__init__(url, clock)
        body, self.options = parse_options(url, {"width": int, "height": int, "fps": float})
        try:
            self.index = int(body)
        except ValueError:
            raise UserError(f"source URL {url!r}: expected camera:INDEX, e.g. camera:0") from None
        self._capture: cv2.VideoCapture | None = None

    def _start_device(self) -> None:
        if sys.platform.startswith("linux") and not Path(f"/dev/video{self.index}").exists():
            raise UserError(f"source {self.url}: no camera /dev/video{self.index}")
        # OpenCV logs its own warnings on a failed open; the one-line error below says it.
        previous = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            capture = cv2.VideoCapture(self.index)
        finally:
            cv2.utils.logging.setLogLevel(previous)
        if not capture.isOpened():
            capture.release()
            raise UserError(f"source {self.url}: OpenCV cannot open camera {self.index}")
        for option, prop in (
            ("width", cv2.CAP_PROP_FRAME_WIDTH),
            ("height", cv2.CAP_PROP_FRAME_HEIGHT),
            ("fps", cv2.CAP_PROP_FPS),
        ):
            if option in self.options:
                capture.set(prop, self.options[option])
        self._capture = capture

    def _grab(self) -> tuple[np.ndarray, np.ndarray | None] | None:
        assert self._capture is not None
        ok, bgr = self._capture.read()
        if not ok:
            return None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None

    def _stop_device(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


class RealSenseSource(_ThreadedSource):
    """`realsense:[SERIAL][?width=W&height=H&fps=F]`: colour + depth aligned to colour,
    depth in metres (the device's depth scale). Needs `pip install 'mac-runtime[realsense]'`."""

    has_depth = True
    # 640x480 at 30 fps: a colour and depth mode every D400 camera offers (Intel RealSense
    # D400 datasheet); a 160x120 model then needs model.resize = true.
    DEFAULT_MODE = {"width": 640, "height": 480, "fps": 30}

    def __init__(self, url: str, clock: Clock) -> None:
        super().__init__(url, clock)
        body, options = parse_options(url, {"width": int, "height": int, "fps": int})
        self.serial = body or None
        self.mode = {**self.DEFAULT_MODE, **options}
        self._pipeline: Any = None
        self._align: Any = None
        self._depth_scale = 0.001

    def _start_device(self) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise UserError(
                f"source {self.url}: needs pyrealsense2; install it with "
                "pip install 'mac-runtime[realsense]'"
            ) from None
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        width, height, fps = self.mode["width"], self.mode["height"], self.mode["fps"]
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as error:
            raise UserError(f"source {self.url}: cannot start the camera ({error})") from None
        self._depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        self._pipeline = pipeline

    def _grab(self) -> tuple[np.ndarray, np.ndarray | None] | None:
        frames = self._pipeline.wait_for_frames(1000)
        aligned = self._align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            return None
        rgb = np.array(color.get_data(), dtype=np.uint8, copy=True)
        metres = np.asarray(depth.get_data(), dtype=np.uint16).astype(np.float32)
        metres *= self._depth_scale
        return rgb, metres

    def _stop_device(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None
