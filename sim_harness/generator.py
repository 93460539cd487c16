"""Track construction: the procedural `generated[:SEED]` track and the design of the shipped
`mini_monaco` (tracks/mini_monaco.json is `mini_monaco_document()` written out).

- `generated_track(seed)`: a closed loop with no walls ("open"), star-shaped around its
  centre so it never crosses itself, smooth (a few random Fourier harmonics of the radius),
  rejected and redrawn until its tightest bend is drivable; cones are scattered on the
  ground outside the road. Same seed, same track.
- `turtle_centre_line(segments)`: a centre line from straights and circular arcs.
"""

from __future__ import annotations

import math

import numpy as np

from sim_harness.track import Track

SAMPLE_SPACING_M = 0.1
GENERATED_WIDTH_M = 1.4
GENERATED_LENGTH_M = (36.0, 40.0)  # drawn per seed
GENERATED_MIN_RADIUS_M = 1.3
GENERATED_CONES = 40


def _resample(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """Closed polyline resampled at (nearly) equal spacing; the result does not repeat the
    first point."""
    closed = np.vstack([points, points[:1]])
    lengths = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    count = max(8, int(round(cumulative[-1] / spacing_m)))
    targets = np.linspace(0.0, cumulative[-1], count, endpoint=False)
    return np.stack(
        [
            np.interp(targets, cumulative, closed[:, 0]),
            np.interp(targets, cumulative, closed[:, 1]),
        ],
        axis=1,
    )


def _max_curvature(points: np.ndarray) -> float:
    forward = np.roll(points, -1, axis=0) - points
    headings = np.arctan2(forward[:, 1], forward[:, 0])
    turn = np.angle(np.exp(1j * (headings - np.roll(headings, 1))))
    return float(np.max(np.abs(turn) / np.linalg.norm(forward, axis=1)))


def generated_track(seed: int = 0) -> Track:
    rng = np.random.default_rng([seed, 0x7EAC])  # a fixed stream id keeps seeds independent
    angles = np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)
    for _ in range(1000):
        radius = np.ones_like(angles)
        for harmonic in range(2, 6):
            amplitude = rng.uniform(0.0, 0.28 / harmonic)
            radius += amplitude * np.cos(harmonic * angles + rng.uniform(0, 2 * math.pi))
        aspect = rng.uniform(0.7, 1.0)
        points = np.stack([radius * np.cos(angles), aspect * radius * np.sin(angles)], axis=1)
        lengths = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)
        scale = rng.uniform(*GENERATED_LENGTH_M) / lengths.sum()
        points = _resample(points * scale, SAMPLE_SPACING_M)
        if 1.0 / _max_curvature(points) >= GENERATED_MIN_RADIUS_M:
            break
    else:  # pragma: no cover - the bounds above make this practically impossible
        raise RuntimeError(f"no drivable track found for seed {seed}")
    # Start on the straightest stretch, so the start line is not in a bend.
    curvature = np.abs(_local_turn(points))
    window = max(1, int(2.0 / SAMPLE_SPACING_M))
    smoothed = np.convolve(
        np.concatenate([curvature, curvature[:window]]), np.ones(window), "valid"
    )
    start = int(np.argmin(smoothed[: len(points)])) + window // 2
    points = np.roll(points, -start, axis=0)
    road = Track(name="road", centre_line=points, width_m=GENERATED_WIDTH_M, closed=True)
    return Track(
        name=f"generated:{seed}",
        centre_line=points,
        width_m=GENERATED_WIDTH_M,
        closed=True,
        cones=_scatter_cones(road, rng),
        description=f"procedural track, seed {seed}: open ground, cones outside the road",
    )


def _local_turn(points: np.ndarray) -> np.ndarray:
    forward = np.roll(points, -1, axis=0) - points
    headings = np.arctan2(forward[:, 1], forward[:, 0])
    return np.angle(np.exp(1j * (headings - np.roll(headings, 1))))


def _scatter_cones(track: Track, rng: np.random.Generator) -> np.ndarray:
    """Cones on the ground 0.3-2.5 m beyond the road edge, at least 0.6 m apart."""
    x_min, y_min, x_max, y_max = track.bounds(margin_m=2.5)
    half = 0.5 * track.width_m
    cones: list[np.ndarray] = []
    for _ in range(5000):
        if len(cones) >= GENERATED_CONES:
            break
        candidate = rng.uniform([x_min, y_min], [x_max, y_max])
        gap = abs(track.project(*candidate).cross_track_m) - half
        if not 0.3 <= gap <= 2.5:
            continue
        if cones and np.min(np.linalg.norm(np.array(cones) - candidate, axis=1)) < 0.6:
            continue
        cones.append(candidate)
    return np.array(cones).reshape(-1, 2)


# --- turtle geometry ---------------------------------------------------------------------
def turtle_centre_line(
    segments: list[tuple[str, float, float]], spacing_m: float = SAMPLE_SPACING_M
) -> np.ndarray:
    """Points along ("straight", length, 0) and ("arc", radius, turn_degrees) pieces,
    starting at the origin heading +x; positive turns are to the left. The last point is
    where the turtle ends (compare it with the origin to check closure)."""
    x = y = heading = 0.0
    points = [(x, y)]
    for kind, size, turn_degrees in segments:
        if kind == "straight":
            count = max(1, int(round(size / spacing_m)))
            for index in range(1, count + 1):
                distance = size * index / count
                points.append((x + distance * math.cos(heading), y + distance * math.sin(heading)))
            x, y = points[-1]
        elif kind == "arc":
            turn = math.radians(turn_degrees)
            sign = 1.0 if turn > 0 else -1.0
            centre_x = x - sign * size * math.sin(heading)
            centre_y = y + sign * size * math.cos(heading)
            count = max(2, int(round(abs(turn) * size / spacing_m)))
            start_angle = heading - sign * math.pi / 2
            for index in range(1, count + 1):
                angle = start_angle + turn * index / count
                points.append(
                    (centre_x + size * math.cos(angle), centre_y + size * math.sin(angle))
                )
            x, y = points[-1]
            heading += turn
        else:
            raise ValueError(f"unknown turtle piece {kind!r}")
    return np.array(points)


# Mini Monaco: start/finish straight, two sharp lefts, a right-left chicane, a hairpin,
# a right-left esse and the last corner back onto the straight. Lengths and radii in m,
# multiplied by MINI_MONACO_SCALE except the hairpin's radius (kept tight); the two free
# straights ("a" heading +x, "b" heading -y) are solved for closure.
MINI_MONACO_SCALE = 1.9
_MINI_MONACO_PIECES: list[tuple[str, float | str, float, bool]] = [
    ("straight", "a", 0.0, True),
    ("arc", 2.0, 90.0, True),
    ("straight", 4.0, 0.0, True),
    ("arc", 1.2, 90.0, True),
    ("straight", 3.0, 0.0, True),
    ("arc", 1.5, -90.0, True),
    ("straight", 4.5, 0.0, True),
    ("arc", 1.0, 180.0, False),  # the hairpin
    ("straight", 5.0, 0.0, True),
    ("arc", 1.2, -90.0, True),
    ("straight", 3.0, 0.0, True),
    ("arc", 2.0, 90.0, True),
    ("straight", "b", 0.0, True),
    ("arc", 2.5, 90.0, True),
]
MINI_MONACO_WIDTH_M = 1.2
MINI_MONACO_WALL_OFFSET_M = 0.8


def _mini_monaco_pieces(a: float, b: float, scale: float) -> list[tuple[str, float, float]]:
    pieces = []
    for kind, size, turn, scaled in _MINI_MONACO_PIECES:
        if isinstance(size, str):
            size = {"a": a, "b": b}[size]
        elif scaled:
            size *= scale
        pieces.append((kind, size, turn))
    return pieces


def mini_monaco_centre_line(scale: float = MINI_MONACO_SCALE) -> np.ndarray:
    """Solve the two free straights so the circuit closes, then return the centre line."""

    # The end point is affine in (a, b): probe it at three values and solve.
    def end(a: float, b: float) -> np.ndarray:
        return turtle_centre_line(_mini_monaco_pieces(a, b, scale), spacing_m=1e3)[-1]

    base = end(1.0, 1.0)
    gradient = np.stack([end(2.0, 1.0) - base, end(1.0, 2.0) - base], axis=1)
    a, b = np.array([1.0, 1.0]) + np.linalg.solve(gradient, -base)
    if a <= 0 or b <= 0:
        raise ValueError(f"mini_monaco does not close with positive straights ({a:.2f}, {b:.2f})")
    points = turtle_centre_line(_mini_monaco_pieces(a, b, scale))
    return points[:-1]  # the last point coincides with the first


def mini_monaco_document() -> dict:
    centre = mini_monaco_centre_line()
    track = Track(name="mini_monaco", centre_line=centre, width_m=MINI_MONACO_WIDTH_M)
    document = track.to_document()
    document["description"] = (
        "closed street circuit, walls both sides: sharp turns, a chicane and a hairpin"
    )
    document["walls"] = [
        {"offset_m": MINI_MONACO_WALL_OFFSET_M},
        {"offset_m": -MINI_MONACO_WALL_OFFSET_M},
    ]
    return document
