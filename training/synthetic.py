"""A small, learnable driving log for tests and benchmarks (no simulator needed).

Each frame shows a bright vertical bar on a dark, noisy background; the bar's column is the
steering (-1 left edge, +1 right edge) and throttle falls in turns (0.5 - 0.3 |steering|),
so a pilot that learns anything at all learns to follow the bar. Steering moves smoothly
over time (a sum of two sines), as a driver's does, so neighbouring frames are alike and a
temporally consistent split matters.

`write_synthetic_tub(..., depth=False)` writes a tub in DonkeyCar's own layout (RGB only;
`cam/image_array`, `user/angle`, `user/throttle`, `user/mode`), optionally with small
catalogs, several sessions and soft-deleted records; `depth=True` adds our
`cam/depth_array` (the bar is 1 m away, the background 5 m).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mac_runtime.tub import DEPTH_KEY, IMAGE_KEY, TubWriter

DONKEYCAR_INPUTS = [IMAGE_KEY, "user/angle", "user/throttle", "user/mode"]
DONKEYCAR_TYPES = ["image_array", "float", "float", "str"]


def synthetic_controls(frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Steering and throttle per frame, float32."""
    rng = np.random.default_rng(seed)
    time = np.arange(frames, dtype=np.float64)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    steering = 0.6 * np.sin(2 * np.pi * time / 47.0 + phase[0]) + 0.3 * np.sin(
        2 * np.pi * time / 13.0 + phase[1]
    )
    throttle = 0.5 - 0.3 * np.abs(steering)
    return steering.astype(np.float32), throttle.astype(np.float32)


def synthetic_frame(
    steering: float, height: int, width: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 H x W x 3 and depth float32 metres H x W for one steering value."""
    bar_width = max(2, width // 10)
    column = int(round((steering + 1.0) / 2.0 * (width - bar_width)))
    column = min(max(column, 0), width - bar_width)
    rgb = rng.integers(0, 40, size=(height, width, 3), dtype=np.uint8)
    rgb[:, column : column + bar_width] = (230, 220, 60)
    depth = np.full((height, width), 5.0, dtype=np.float32)
    depth[:, column : column + bar_width] = 1.0
    return rgb, depth


def write_synthetic_tub(
    path: str | Path,
    frames: int = 200,
    height: int = 120,
    width: int = 160,
    depth: bool = True,
    sessions: int = 1,
    max_len: int = 1000,
    delete: Iterable[int] = (),
    seed: int = 0,
) -> Path:
    """Write `frames` records split evenly over `sessions` (each session a new TubWriter on
    the same folder, as DonkeyCar starts one per drive), then soft-delete the record
    indexes in `delete`. Returns the tub path."""
    path = Path(path)
    inputs, types = list(DONKEYCAR_INPUTS), list(DONKEYCAR_TYPES)
    if depth:
        inputs.append(DEPTH_KEY)
        types.append("depth_array")
    steering, throttle = synthetic_controls(frames, seed)
    rng = np.random.default_rng(seed + 1)
    bounds = np.linspace(0, frames, sessions + 1).round().astype(int)
    timestamp_ms = 1_700_000_000_000
    writer: TubWriter | None = None
    for session in range(sessions):
        writer = TubWriter(path, inputs, types, metadata={"source": "synthetic"}, max_len=max_len)
        for frame in range(bounds[session], bounds[session + 1]):
            rgb, depth_m = synthetic_frame(float(steering[frame]), height, width, rng)
            record = {
                IMAGE_KEY: rgb,
                "user/angle": float(steering[frame]),
                "user/throttle": float(throttle[frame]),
                "user/mode": "user",
            }
            if depth:
                record[DEPTH_KEY] = depth_m
            writer.write(record, timestamp_ms=timestamp_ms + 50 * frame)
        if session < sessions - 1:
            writer.close()
    assert writer is not None
    for index in delete:
        writer.delete(int(index))
    writer.close()
    return path
