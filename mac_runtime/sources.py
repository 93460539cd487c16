"""Frame sources, chosen by URL: `camera:INDEX`, `realsense:`, `replay:TUB`, `sim:TRACK`.

A source is polled by the loop once per tick with `latest()`, which never blocks: it
returns the newest frame the source has, or None if it has never produced one. Whether
that frame is new is for the loop to decide from its `sequence`.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from typing import Any

from mac_runtime.clock import Clock
from mac_runtime.errors import UserError
from mac_runtime.messages import RgbdFrame


class FrameSource(ABC):
    """Base class of every frame source. Subclasses implement the underscored methods."""

    #: True when frames carry a depth image.
    has_depth: bool = False

    def __init__(self, url: str, clock: Clock) -> None:
        self.url = url
        self.clock = clock
        self._opened = False

    def open(self) -> None:
        """Start the source. Raises UserError with a one-line reason if it cannot."""
        if not self._opened:
            self._open()
            self._opened = True

    def latest(self) -> RgbdFrame | None:
        if not self._opened:
            raise RuntimeError(f"source {self.url} used before open()")
        return self._latest()

    def close(self) -> None:
        if self._opened:
            self._opened = False
            self._close()

    @property
    @abstractmethod
    def frame_size(self) -> tuple[int, int]:
        """(height, width) of the frames this source produces; known after open()."""

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _latest(self) -> RgbdFrame | None: ...

    def _close(self) -> None:  # noqa: B027 - optional hook
        pass

    def __enter__(self) -> FrameSource:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# scheme -> "module:Class". Imported on demand, so a missing optional dependency only
# matters to the URL that needs it.
SOURCE_SCHEMES: dict[str, str] = {
    "camera": "mac_runtime.camera_sources:CameraSource",
    "realsense": "mac_runtime.camera_sources:RealSenseSource",
    "replay": "mac_runtime.replay:ReplaySource",
    "sim": "sim_harness.source:SimSource",
}


def scheme_of(url: str) -> str:
    scheme, sep, _ = url.partition(":")
    if not sep or not scheme:
        raise UserError(f"source URL {url!r}: expected SCHEME:..., one of {sorted(SOURCE_SCHEMES)}")
    return scheme


def load_class(table: dict[str, str], scheme: str, url: str, kind: str) -> Any:
    if scheme not in table:
        raise UserError(
            f"{kind} URL {url!r}: unknown scheme {scheme!r}; use one of {sorted(table)}"
        )
    module_name, _, class_name = table[scheme].partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, class_name)


def open_source(url: str, clock: Clock, **options: Any) -> FrameSource:
    """Create (not yet open) the source for `url`."""
    source_class = load_class(SOURCE_SCHEMES, scheme_of(url), url, "source")
    return source_class(url, clock, **options)
