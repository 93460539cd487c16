"""A preallocated ring buffer of the last T preprocessed frames, always readable as one
contiguous tensor in the model's layout, with no allocation and no window copy per tick.

How: the window is a run of W "units" (a unit is one whole frame (C, H, W) for NTCHW, one
channel plane (H, W) for NCTHW, so W = T or C*T). Units live in storage of 2*L units with
L = W, and every unit is written twice, at slot `q mod L` and `q mod L + L` (the classic
mirrored ring). Any W consecutive logical units are then the contiguous slice starting at
`start mod L`, whatever the wrap. A push preprocesses the frame straight into one copy of
its units (for NCTHW its C planes land T units apart: a strided view) and copies them to
the mirror: one preprocess and one frame copy per tick, whatever T.

The newest frame is always the last time-step of the window; before T frames have been
pushed the window is not `full` (the loop keeps the car neutral), unless the buffer pads
with the first frame as DonkeyCar does.
"""

from __future__ import annotations

import numpy as np

from mac_runtime.contract import InputSpec
from mac_runtime.preprocess import preprocess_frame


class FrameRing:
    """The last `spec.seq_len` frames of one input, preprocessed as `spec` says."""

    def __init__(self, spec: InputSpec, pad_with_first_frame: bool = False) -> None:
        if spec.layout not in ("NTCHW", "NCTHW"):
            raise ValueError(f"unknown layout {spec.layout!r}")
        self.spec = spec
        self.pad_with_first_frame = pad_with_first_frame
        self.seq_len = spec.seq_len
        channels = len(spec.channels)
        self._channels = channels
        if spec.layout == "NTCHW":
            unit_shape: tuple[int, ...] = (channels, spec.height, spec.width)
            self._window_units = spec.seq_len
            self._channel_stride = 0  # a unit holds every channel
        else:
            unit_shape = (spec.height, spec.width)
            self._window_units = channels * spec.seq_len
            self._channel_stride = spec.seq_len  # channel c's planes are T units apart
        units = self._window_units
        self._storage = np.zeros((2 * units, *unit_shape), dtype=np.float32)
        # Per start slot, built once: where the newest frame is preprocessed to (a (C, H, W)
        # view into the storage) and the (mirror, primary) unit pairs copied after it, so a
        # push writes the frame once plus its mirror, and allocates nothing.
        self._targets: list[tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]] = []
        for start in range(units):
            first = (start + spec.seq_len - 1) % units
            if self._channel_stride == 0:
                primary = self._storage[first]
                positions = [first]
            else:
                step = self._channel_stride
                # positions first + c*T < 2W: past W they are the mirror half, same thing
                primary = self._storage[first : first + (channels - 1) * step + 1 : step]
                positions = [first + channel * step for channel in range(channels)]
            pairs = [
                (self._storage[p + units if p < units else p - units], self._storage[p])
                for p in positions
            ]
            self._targets.append((primary, pairs))
        # Holds the previous frame while it is written again (push_again), needed only where
        # the previous frame's slots and the new ones overlap (T = 1); per start slot.
        self._scratch = np.zeros((channels, spec.height, spec.width), dtype=np.float32)
        self._overlaps_previous = [
            np.shares_memory(self._targets[start][0], self._targets[start - 1][0])
            for start in range(units)
        ]
        # One view per possible start slot, built once, so reading the window allocates
        # nothing (not even an ndarray header).
        self._views = [
            self._storage[start : start + units].reshape(spec.shape) for start in range(units)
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
        primary, pairs = self._targets[self._count % self._window_units]
        preprocess_frame(rgb, depth, self.spec, out=primary)
        self._commit(pairs)

    def push_again(self) -> None:
        """Append the last pushed frame once more (no new camera frame this tick), without
        preprocessing it again."""
        if self._count == 0:
            raise RuntimeError("push_again() before any frame was pushed")
        slot = self._count % self._window_units
        previous, _ = self._targets[slot - 1]  # slot -1 is the last one
        primary, pairs = self._targets[slot]
        if self._overlaps_previous[slot]:
            np.copyto(self._scratch, previous)
            previous = self._scratch
        np.copyto(primary, previous)
        self._commit(pairs)

    def _commit(self, pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
        for mirror, written in pairs:
            np.copyto(mirror, written)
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
        return self._views[(self._count - 1) % self._window_units]

    def window_slot(self) -> int:
        """Index of the current window view (0..W-1), for callers that prebuilt feeds."""
        return (self._count - 1) % self._window_units

    @property
    def views(self) -> list[np.ndarray]:
        """Every window view the ring can return, in slot order."""
        return self._views
