"""The frame-source port, and the factory that creates a source from its URL.

Sources are found by URL scheme in the `mac_runtime.sources` entry-point group
(`mac_runtime.plugins`): `camera:INDEX`, `realsense:`, `replay:TUB`, `sim:TRACK`, ...

A source is polled by the loop once per tick with `latest()`, which never blocks: it
returns the newest frame the source has, or None if it has never produced one. Whether
that frame is new is for the loop to decide from its `sequence`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

from mac_runtime.clock import Clock
from mac_runtime.messages import RgbdFrame
from mac_runtime.plugins import SOURCES, class_for_url

if TYPE_CHECKING:
    from mac_runtime.frame_prep import FramePreparer


class FrameSource(ABC):
    """Base class of every frame source. Subclasses implement the underscored methods."""

    #: True when frames carry a depth image.
    has_depth: bool = False
    #: True for a source that decodes on its own thread and prepares there (`_prepare`).
    prepares_ahead: bool = False
    #: True when `latest()` gives the newest frame (a camera); False when it serves its
    #: frames in order (recordings), so the frame after the last one served comes next.
    serves_newest: bool = True

    def __init__(self, url: str, clock: Clock) -> None:
        self.url = url
        self.clock = clock
        self._opened = False
        self._preparer: FramePreparer | None = None

    def set_preparer(self, preparer: FramePreparer | None) -> None:
        """The pilot's preprocessing, for a source that decodes on its own thread to run
        there as each frame arrives (`mac_runtime.frame_prep`); from the next frame on."""
        previous, self._preparer = self._preparer, preparer
        if previous is not None and previous is not preparer:
            previous.detach()
        if preparer is not None and self.prepares_ahead:
            preparer.attach(serves_newest=self.serves_newest)

    def _prepare(self, rgb: Any, depth: Any) -> None:
        """Subclasses call this on their own thread for every decoded frame."""
        preparer = self._preparer
        if preparer is not None:
            preparer.prepare(rgb, depth)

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
            if self._preparer is not None:
                self._preparer.detach()  # nothing more will be prepared for it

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


def create_source(url: str, clock: Clock, **options: Any) -> FrameSource:
    """Create (not yet open) the source for `url`, found by its scheme."""
    source_class = class_for_url(SOURCES, url)
    return source_class(url, clock, **options)
