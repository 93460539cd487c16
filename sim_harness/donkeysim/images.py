"""Camera settings from `cam_config`, and the images a telemetry message carries.

`cam_config` (sdsandbox `TcpCarHandler.ParseCamConfig` -> `CameraSensor.SetConfig`): a
field that is 0 (or absent) keeps the current value, as in the Unity sim. What we do with
each field (docs/donkeysim.md, "cam_config"):

- `img_w`, `img_h`: the image size (8-1280 x 8-960 here);
- `img_d`: 3 (colour) or 1 (grey, one channel);
- `img_enc`: `JPG` (quality 75, Unity's `EncodeToJPG` default), `PNG` or `TGA`;
- `fov`: Unity's `Camera.fieldOfView`, the VERTICAL field of view in degrees; our camera is
  set by its horizontal one, so it is converted for the image's aspect ratio;
- `offset_y` / `offset_z`: the camera's height and forward offset in scene units (divided
  by 8 into our metres, like positions); `rot_x`: its downward pitch in degrees (Unity:
  a positive rotation about x tilts the camera down);
- `offset_x`, `rot_y`, `rot_z`, `fish_eye_x/y`: our camera cannot do them; logged, ignored;
- `depth`: our extension. "1" adds `image_depth` (base64 16-bit PNG, millimetres, 0 =
  nothing within range) to every telemetry; "0" stops it.

The decoders (`decode_image`, `decode_depth`) are the client side's.
"""

from __future__ import annotations

import base64
import binascii
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from mac_runtime.image_header import declared_size, size_problem
from sim_harness.camera import CameraConfig
from sim_harness.donkeysim.framing import flag, integer, number, text
from sim_harness.donkeysim.mapping import UNITY_UNITS_PER_METRE

ENCODINGS = ("JPG", "PNG", "TGA")
JPEG_QUALITY = 75  # Unity Texture2D.EncodeToJPG's default quality
PNG_COMPRESSION = 1  # fast; depth PNGs are decoded on the same machine most of the time
MAX_WIDTH, MAX_HEIGHT = 1280, 960
MM_PER_M = 1000.0
# What a client decodes at most (`mac_runtime.image_header`): a hostile server's small PNG
# or JPEG can declare a huge picture (a 1 MB PNG of 20000 x 20000 decodes into 1.2 GB), so
# the size in its header is read first. Generous against what the Unity sim can be asked for.


@dataclass(frozen=True)
class ImageSettings:
    camera: CameraConfig
    encoding: str = "JPG"
    channels: int = 3
    depth: bool = False

    @classmethod
    def from_camera(cls, camera: CameraConfig) -> ImageSettings:
        return cls(camera=camera)

    def updated(self, message: dict[str, Any], problem: Callable[[str], None]) -> ImageSettings:
        """These settings changed by a `cam_config` message. ValueError (nothing changed)
        when a field holds something that is not a number, or the camera it asks for is
        impossible."""

        def field(key: str, read: Callable[[Any], Any] = number) -> Any:
            if key not in message:
                return None
            value = read(message[key])
            if value is None:
                raise ValueError(f"{key}={str(message[key])[:20]!r} is not a valid value")
            return value

        camera, settings = self.camera, self
        width, height = field("img_w", integer) or 0, field("img_h", integer) or 0
        if width or height:
            if not (8 <= width <= MAX_WIDTH and 8 <= height <= MAX_HEIGHT):
                raise ValueError(
                    f"img_w x img_h {width} x {height} outside 8-{MAX_WIDTH} x 8-{MAX_HEIGHT}"
                )
            camera = replace(camera, width=width, height=height)
        fov = field("fov") or 0.0
        if fov:
            if not 1.0 <= fov <= 179.0:
                raise ValueError(f"fov {fov} outside 1-179 degrees")
            half = math.atan(math.tan(math.radians(fov) / 2) * camera.width / camera.height)
            camera = replace(camera, horizontal_fov_deg=math.degrees(2 * half))
        height_m = (field("offset_y") or 0.0) / UNITY_UNITS_PER_METRE
        forward_m = (field("offset_z") or 0.0) / UNITY_UNITS_PER_METRE
        if height_m or forward_m:
            camera = replace(
                camera,
                mount_height_m=height_m or camera.mount_height_m,
                mount_forward_m=forward_m or camera.mount_forward_m,
            )
        pitch = field("rot_x") or 0.0
        if pitch:
            camera = replace(camera, pitch_down_deg=pitch)
        for key in ("offset_x", "rot_y", "rot_z", "fish_eye_x", "fish_eye_y"):
            if field(key):
                problem(f"cam_config: {key} is not supported by this simulator; ignored")
        channels = field("img_d", integer) or 0
        if channels:
            if channels not in (1, 3):
                raise ValueError(f"img_d {channels}: use 3 (colour) or 1 (grey)")
            settings = replace(settings, channels=channels)
        encoding = field("img_enc", text)
        if encoding and encoding != "0":
            if encoding.upper() not in ENCODINGS:
                raise ValueError(f"img_enc {encoding[:10]!r}: use one of {', '.join(ENCODINGS)}")
            settings = replace(settings, encoding=encoding.upper())
        depth = field("depth", flag)
        if depth is not None:
            settings = replace(settings, depth=depth)
        return replace(settings, camera=camera)  # replace() validated each camera (ValueError)


def _tga(image: np.ndarray) -> bytes:
    """Uncompressed true-colour (24-bit) or grey (8-bit) TGA, top-left origin."""
    height, width = image.shape[:2]
    grey = image.ndim == 2
    descriptor = 0x20  # bit 5: rows from the top
    header = struct.pack(
        "<BBBHHBHHHHBB",
        0,
        0,
        3 if grey else 2,
        0,
        0,
        0,
        0,
        0,
        width,
        height,
        8 if grey else 24,
        descriptor,
    )
    pixels = image if grey else image[:, :, ::-1]  # TGA stores BGR
    return header + np.ascontiguousarray(pixels).tobytes()


def encode_image(rgb: np.ndarray, settings: ImageSettings) -> str:
    """The `image` field: base64 of the frame in the configured encoding."""
    if settings.channels == 1:
        image = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    else:
        image = rgb[:, :, ::-1]  # OpenCV writes BGR
    if settings.encoding == "TGA":
        data = _tga(image if settings.channels == 1 else rgb)
    elif settings.encoding == "PNG":
        ok, encoded = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        data = encoded.tobytes()
    else:
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        data = encoded.tobytes()
    return base64.b64encode(data).decode("ascii")


def encode_depth(depth: np.ndarray) -> str:
    """The `image_depth` field: base64 of a 16-bit grey PNG, depth in millimetres."""
    millimetres = np.clip(np.rint(depth * MM_PER_M), 0, 65535).astype(np.uint16)
    ok, encoded = cv2.imencode(".png", millimetres, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    return base64.b64encode(encoded.tobytes()).decode("ascii")


def _bytes(field: Any, name: str) -> bytes:
    if not isinstance(field, str) or not field:
        raise ValueError(f"{name} is not a base64 text")
    try:
        return base64.b64decode(field, validate=True)
    except (binascii.Error, ValueError):
        raise ValueError(f"{name} is not valid base64") from None


def _cv2_decode(data: bytes, flags: int, name: str) -> np.ndarray | None:
    """A PNG or JPEG through OpenCV once its declared size is known to be sane."""
    size = declared_size(data)
    if size is None:
        return None
    oversize = size_problem(size)
    if oversize is not None:
        raise ValueError(f"{name} {oversize}")
    try:
        return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error:
        return None


def decode_image(field: Any) -> np.ndarray:
    """`image` -> H x W x 3 uint8 RGB (a grey image is spread to three channels); JPG, PNG
    and TGA. ValueError when it is not an image (or one larger than we decode)."""
    data = _bytes(field, "image")
    image = _cv2_decode(data, cv2.IMREAD_COLOR, "image")
    if image is None:
        image = _decode_tga(data)
    if image is None:
        raise ValueError("image is not a JPG, PNG or TGA picture")
    return np.ascontiguousarray(image[:, :, ::-1])


def _decode_tga(data: bytes) -> np.ndarray | None:
    """The uncompressed TGAs our server writes (what OpenCV cannot read); BGR like cv2."""
    if len(data) < 18:
        return None
    kind, width, height, bits, descriptor = (
        data[2],
        *struct.unpack("<HH", data[12:16]),
        data[16],
        data[17],
    )
    channels = {(2, 24): 3, (3, 8): 1}.get((kind, bits))
    if channels is None or data[0] != 0 or width == 0 or height == 0:
        return None
    size = width * height * channels
    if len(data) < 18 + size:
        return None
    pixels = np.frombuffer(data, dtype=np.uint8, count=size, offset=18)
    image = (
        pixels.reshape(height, width, channels) if channels == 3 else pixels.reshape(height, width)
    )
    if not descriptor & 0x20:
        image = image[::-1]
    if channels == 1:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return image


def decode_depth(field: Any) -> np.ndarray:
    """`image_depth` -> H x W float32 metres. ValueError when it is not a 16-bit PNG."""
    image = _cv2_decode(_bytes(field, "image_depth"), cv2.IMREAD_UNCHANGED, "image_depth")
    if image is None or image.dtype != np.uint16 or image.ndim != 2:
        raise ValueError("image_depth is not a 16-bit grey PNG")
    return image.astype(np.float32) / np.float32(MM_PER_M)
