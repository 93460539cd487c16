"""A preallocated ring buffer of the last T preprocessed frames, always readable as one
contiguous tensor in the model's layout, with no allocation and no window copy per tick.

How: the window is a run of W "units" (a unit is one whole frame (C, H, W) for NTCHW, one
channel plane (H, W) for NCTHW, so W = T or C*T). The window starting at slot s (0 <= s < W)
is the contiguous slice [s, s + W) of a storage of 2W - 1 units, so any W consecutive
logical units are one slice whatever the wrap (a mirrored ring). A push preprocesses the
newest frame straight into the units the next windows read (for NCTHW its C planes land T
units apart: a strided view). A unit is read by the T windows of its lifetime at one
storage index, or, when those windows wrap from slot W - 1 to slot 0, at that index and at
the index W units lower: only then is it copied there too. So of every W pushes T - 1 copy
the frame (for NCTHW with 4 channels, 1 in 6 at T = 3); the others only preprocess it.

The newest frame is always the last time-step of the window; before T frames have been
pushed the window is not `full` (the loop keeps the car neutral), unless the buffer pads
with the first frame as DonkeyCar does.
"""

from __future__ import annotations

import numpy as np

from mac_runtime.contract import InputSpec
from mac_runtime.preprocess import preprocess_frame


def copy_holding_gil(target: np.ndarray, source: np.ndarray) -> None:
    """`np.copyto(target, source)` for float32 frames, done without releasing the GIL.

    Why: numpy releases the GIL for a copy this large (300 kB), and a background thread
    (the decoder, the tub writer) that takes it then makes the loop thread wait to get it
    back; on the 2-core VM such a wait lasted 2-4 ms against a 60 µs copy, in up to 1% of
    wall-clock ticks, and set the overhead p99 (docs/runtime.md). A memoryview assignment
    is a plain memcpy under the GIL. Contiguous arrays are copied in one piece, a strided
    (C, H, W) unit of an NCTHW ring plane by plane; anything else goes to numpy.
    """
    if target.shape == source.shape and target.dtype == source.dtype:
        if target.flags.c_contiguous and source.flags.c_contiguous:
            memoryview(target).cast("B")[:] = memoryview(source).cast("B")
            return
        if target.ndim == 3 and target[0].flags.c_contiguous and source[0].flags.c_contiguous:
            for target_plane, source_plane in zip(target, source, strict=True):
                memoryview(target_plane).cast("B")[:] = memoryview(source_plane).cast("B")
            return
    np.copyto(target, source)


class FrameRing:
    """The last `spec.seq_len` frames of one input, preprocessed as `spec` says."""

    def __init__(self, spec: InputSpec, pad_with_first_frame: bool = False) -> None:
        if spec.layout not in ("NTCHW", "NCTHW"):
            raise ValueError(f"unknown layout {spec.layout!r}")
        self.spec = spec
        self.pad_with_first_frame = pad_with_first_frame
        self.seq_len = seq_len = spec.seq_len
        channels = len(spec.channels)
        if spec.layout == "NTCHW":
            unit_shape: tuple[int, ...] = (channels, spec.height, spec.width)
            units = seq_len
            step = 0  # a unit holds every channel
        else:
            unit_shape = (spec.height, spec.width)
            units = channels * seq_len
            step = seq_len  # channel c's planes are T units apart
        slots = units  # window start slots
        self._slots = slots
        self._storage = np.zeros((slots + units - 1, *unit_shape), dtype=np.float32)
        # Per start slot, built once: where the newest frame is preprocessed to (a (C, H, W)
        # view into the storage) and the copies the windows after the wrap read, so a push
        # allocates nothing.
        self._targets: list[tuple[np.ndarray, np.ndarray | None]] = []
        for start in range(slots):
            newest = start + seq_len - 1  # the newest time-step's unit (channel 0)
            if step == 0:
                primary = self._storage[newest]
            else:
                primary = self._storage[newest : newest + (channels - 1) * step + 1 : step]
            wraps = newest >= slots  # its lifetime's windows run past slot W - 1
            lower = newest - slots
            copy = None
            if wraps and step == 0:
                copy = self._storage[lower]
            elif wraps:
                copy = self._storage[lower : lower + (channels - 1) * step + 1 : step]
            self._targets.append((primary, copy))
        # Holds the previous frame while it is written again (push_again) where the previous
        # frame's units and the new ones overlap (T = 1 with several channels).
        self._scratch = np.zeros((channels, spec.height, spec.width), dtype=np.float32)
        self._overlaps_previous = [
            np.shares_memory(self._targets[start][0], self._targets[start - 1][0])
            for start in range(slots)
        ]
        # One view per start slot, built once, so reading the window allocates nothing (not
        # even an ndarray header).
        self._views = [
            self._storage[start : start + units].reshape(spec.shape) for start in range(slots)
        ]
        self._count = 0  # frames pushed since the last reset (pads included)

    # --- state -------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return self._count

    @property
    def full(self) -> bool:
        return self._count >= self.seq_len

    def reset(self) -> None:
        """Forget every frame; the window is not full until T new frames arrive."""
        self._count = 0

    # --- writing -----------------------------------------------------------------------
    def push(self, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Preprocess one frame straight into the ring as the newest time-step."""
        primary, copy = self._targets[self._count % self._slots]
        preprocess_frame(rgb, depth, self.spec, out=primary)
        self._commit(primary, copy)

    def push_prepared(self, planes: np.ndarray) -> None:
        """Append a frame already preprocessed as `spec` says ((C, H, W) float32, from
        `mac_runtime.frame_prep`): a copy instead of the preprocessing."""
        primary, copy = self._targets[self._count % self._slots]
        copy_holding_gil(primary, planes)
        self._commit(primary, copy)

    def next_buffers(self) -> tuple[np.ndarray, ...] | None:
        """The units the next push writes ((C, H, W) views: the newest time-step, then its
        mirror copy if it has one), for the pilot to lend while the ring is not read
        (`mac_runtime.frame_prep`); None where they overlap the last frame (T = 1 with
        several channels), which `push_again` must still read."""
        slot = self._count % self._slots
        if self._overlaps_previous[slot]:
            return None
        primary, copy = self._targets[slot]
        return (primary,) if copy is None else (primary, copy)

    def push_written(self) -> None:
        """Append the frame already written into `next_buffers()` (and its mirror)."""
        self._advance()

    def push_again(self) -> None:
        """Append the last pushed frame once more (no new camera frame this tick), without
        preprocessing it again."""
        if self._count == 0:
            raise RuntimeError("push_again() before any frame was pushed")
        slot = self._count % self._slots
        previous, _ = self._targets[slot - 1]  # slot -1 is the last one
        primary, copy = self._targets[slot]
        if self._overlaps_previous[slot]:
            copy_holding_gil(self._scratch, previous)
            previous = self._scratch
        copy_holding_gil(primary, previous)
        self._commit(primary, copy)

    def _commit(self, primary: np.ndarray, copy: np.ndarray | None) -> None:
        if copy is not None:
            copy_holding_gil(copy, primary)
        self._advance()

    def _advance(self) -> None:
        self._count += 1
        if self._count == 1 and self.pad_with_first_frame:
            # DonkeyCar pads its frame deque with copies of the first frame.
            for _ in range(self.seq_len - 1):
                self.push_again()

    # --- reading -----------------------------------------------------------------------
    def window(self) -> np.ndarray:
        """The window in the model's layout at batch 1, oldest time-step first: a
        contiguous view into the ring (valid until the next push). Raises if not full."""
        if not self.full:
            raise RuntimeError(f"window not full: {self._count} of {self.seq_len} frames")
        return self._views[(self._count - 1) % self._slots]

    def window_slot(self) -> int:
        """Index of the current window view (0..W-1), for callers that prebuilt feeds."""
        return (self._count - 1) % self._slots

    @property
    def views(self) -> list[np.ndarray]:
        """Every window view the ring can return, in slot order."""
        return self._views
