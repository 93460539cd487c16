"""Preprocessing ahead of the tick: a source's own thread turns each new frame into the
pilot's input while the control thread waits for its deadline.

Why: preprocessing one 120 x 160 RGB-D frame (`mac_runtime.preprocess.preprocess_frame`:
three strided uint8 planes cast and scaled, depth clipped and scaled, 300 kB of float32
written) is most of the loop's own cost per tick, more so right after inference has
emptied the caches. A camera delivers its frame up to a period before the tick that uses
it, so a source that decodes on its own thread (cameras, replay) also preprocesses there,
and the tick only copies the finished planes into the pilot's buffer.

How: the pilot owns a `FramePreparer` for its contract's input; the loop hands it to the
source (`FrameSource.set_preparer`) before opening it. The source calls `prepare(rgb,
depth)` on its thread as a frame is decoded; the pilot's `push` calls `take(rgb)` and gets
the planes prepared from that very array (matched by identity, so a frame is never paired
with another frame's planes), or None, and then preprocesses the frame itself as before.
Both paths run the same function with the same spec, so the pilot's input is bit for bit
the same either way (tests/test_frame_prep.py). At most `capacity` prepared frames are
kept; the oldest go first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from mac_runtime.contract import InputSpec
from mac_runtime.preprocess import preprocess_frame

# More than a camera or the replay decoder keeps ahead of the loop (8 frames).
DEFAULT_CAPACITY = 16


class FramePreparer:
    """Frames preprocessed by a source's thread, waiting for the pilot's next push."""

    def __init__(self, spec: InputSpec, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.spec = spec
        self.capacity = capacity
        self._lock = threading.Lock()
        # id(rgb) -> (rgb, planes); the array is kept so that its id is not reused.
        self._prepared: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.prepared = 0  # frames prepared (statistics)
        self.taken = 0  # pushes that found their frame prepared
        self.failed = 0  # frames the spec cannot take (the pilot's push says why)

    def prepare(self, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """On the source's thread: preprocess one decoded frame for the pilot. A frame the
        spec cannot take (no depth for a depth model, say) is left to the pilot, whose push
        raises the error the loop reports."""
        try:
            planes = preprocess_frame(rgb, depth, self.spec)
        except Exception:  # noqa: BLE001 - never on the source's thread: push raises it again
            self.failed += 1
            return
        with self._lock:
            self._prepared[id(rgb)] = (rgb, planes)
            while len(self._prepared) > self.capacity:
                self._prepared.popitem(last=False)
            self.prepared += 1

    def take(self, rgb: np.ndarray) -> np.ndarray | None:
        """On the loop thread: the planes prepared from `rgb` itself, or None. Frames
        prepared before it are dropped: the loop never goes back to an older frame."""
        key = id(rgb)
        with self._lock:
            if key not in self._prepared:
                return None
            while True:
                older, entry = self._prepared.popitem(last=False)
                if older == key:
                    break
        self.taken += 1  # the same array: its id cannot be reused while it is kept
        return entry[1]
