"""The designs of the shipped extra tracks, and the closure solver they share with the
held-out family (`sim_harness.heldout`).

Each shipped track file in sim_harness/tracks/ (besides mini_monaco, which is
`sim_harness.generator.mini_monaco_document()`) is `SHIPPED_DESIGNS[name]()` written out
with `write_track_document`:

- `switchback`: walled (1.2 m road, walls 0.8 m off the centre line, as mini_monaco): a long
  back straight, then three alternating 180-degree hairpins down the far side, a zig-zag
  whose legs are 2.3 m apart (58 m; the expert laps it in about 24 s).
- `sweeper`: open ground, 1.4 m road, cones along the outside of every bend: long straights
  (up to 20 m) and 5-8 m radius sweeps, left and right, where the expert reaches its 3 m/s
  top speed (115 m, about 38 s a lap).
- `hillclimb`: open ground, 1.4 m road: a back straight, then five alternating hairpins
  (1.25-1.4 m) zig-zag down, legs 2.5-2.8 m apart across the grass, cones outside the
  bends and scattered beyond the road (70 m; about 31 s a lap).
- `paddock`: open ground, clockwise: two switchbacks (opposite 1.25-1.3 m hairpins joined
  by 2.1-2.4 m), an esse and wide corners, cones as hillclimb (70 m; about 30 s). Its turn
  sequence was drawn like kart's, from its own random stream.
- `kart`: walled, tight: 1.0-1.4 m bends, four hairpins and two esses on a 41 m lap, no
  straight longer than 2.2 m (about 23 s a lap). Its turn sequence was drawn at random
  (corners, hairpins and esses as in `sim_harness.heldout`) and kept for being the most
  twisting of the valid draws.

A design is a list of turtle pieces (`sim_harness.generator.turtle_centre_line`) in which
two straights of different headings are left free ("a", "b") and solved so the loop closes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mac_runtime.atomic import write_text_atomic
from sim_harness.generator import turtle_centre_line
from sim_harness.track import Track

# A piece is ("straight", length_or_free_name, 0) or ("arc", radius, turn_degrees).
Piece = tuple[str, float | str, float]

STREET_WIDTH_M = 1.2  # mini_monaco's road and walls
STREET_WALL_OFFSET_M = 0.8
OPEN_WIDTH_M = 1.4  # the generated tracks' road
MIN_FREE_STRAIGHT_M = 0.5


class ClosureError(ValueError):
    """The free straights cannot close this loop (a negative or too short length)."""


def solve_closure(pieces: Sequence[Piece]) -> list[tuple[str, float, float]]:
    """The pieces with the two free straights ("a" and "b") replaced by the lengths that
    bring the turtle back to its start. The end point is affine in the two lengths (each
    straight shifts everything after it along its own heading), so three probes solve it.
    The turns must add up to a whole number of turns."""
    total_turn = sum(turn for kind, _, turn in pieces if kind == "arc")
    if abs(total_turn % 360.0) > 1e-6 and abs(total_turn % 360.0 - 360.0) > 1e-6:
        raise ClosureError(f"the turns add up to {total_turn:g} degrees, not a whole loop")

    def filled(a: float, b: float) -> list[tuple[str, float, float]]:
        values = {"a": a, "b": b}
        return [
            (kind, values[size] if isinstance(size, str) else float(size), turn)
            for kind, size, turn in pieces
        ]

    def end(a: float, b: float) -> np.ndarray:
        return turtle_centre_line(filled(a, b), spacing_m=1e3)[-1]

    base = end(1.0, 1.0)
    gradient = np.stack([end(2.0, 1.0) - base, end(1.0, 2.0) - base], axis=1)
    if abs(np.linalg.det(gradient)) < 1e-6:
        raise ClosureError("the two free straights are parallel")
    a, b = np.array([1.0, 1.0]) + np.linalg.solve(gradient, -base)
    if a < MIN_FREE_STRAIGHT_M or b < MIN_FREE_STRAIGHT_M:
        raise ClosureError(f"the loop closes only with straights of {a:.2f} m and {b:.2f} m")
    return filled(float(a), float(b))


def closed_centre_line(pieces: Sequence[Piece]) -> np.ndarray:
    """The closed centre line of a design (the first point is not repeated at the end)."""
    points = turtle_centre_line(solve_closure(pieces))
    if np.linalg.norm(points[-1] - points[0]) > 1e-6:  # pragma: no cover - solved above
        raise ClosureError("the loop does not close")
    return points[:-1]


def straight_midpoint_s(pieces: Sequence[tuple[str, float, float]]) -> float:
    """Distance along the loop of the middle of its longest straight: the start line."""
    s_m, best_length, best_s = 0.0, -1.0, 0.0
    for kind, size, turn in pieces:
        length = size if kind == "straight" else abs(math.radians(turn)) * size
        if kind == "straight" and size > best_length:
            best_length, best_s = size, s_m + 0.5 * size
        s_m += length
    return best_s


def _street_document(name: str, description: str, pieces: Sequence[Piece]) -> dict[str, Any]:
    centre = closed_centre_line(pieces)
    track = Track(name=name, centre_line=centre, width_m=STREET_WIDTH_M)
    document = track.to_document()
    document["description"] = description
    document["walls"] = [{"offset_m": STREET_WALL_OFFSET_M}, {"offset_m": -STREET_WALL_OFFSET_M}]
    document["start_s_m"] = round(straight_midpoint_s(solve_closure(pieces)), 3)
    return document


# --- switchback ----------------------------------------------------------------------------
# Start on the bottom straight heading +x; two 90-degree lefts up the right-hand side onto the
# top straight heading -x; then left, right, left hairpins zig-zag down to the bottom
# straight. The legs of the zig-zag are 2 x SWITCHBACK_HAIRPIN_M apart.
SWITCHBACK_HAIRPIN_M = 1.15
_SWITCHBACK: list[Piece] = [
    ("straight", "a", 0.0),
    ("arc", 2.0, 90.0),
    ("straight", "b", 0.0),
    ("arc", 2.0, 90.0),
    ("straight", 11.0, 0.0),
    ("arc", SWITCHBACK_HAIRPIN_M, 180.0),
    ("straight", 8.0, 0.0),
    ("arc", SWITCHBACK_HAIRPIN_M, -180.0),
    ("straight", 8.0, 0.0),
    ("arc", SWITCHBACK_HAIRPIN_M, 180.0),
]


def switchback_document() -> dict[str, Any]:
    return _street_document(
        "switchback",
        "walled mountain road: a back straight, then left-right-left hairpins zig-zag down",
        _SWITCHBACK,
    )


# --- sweeper -------------------------------------------------------------------------------
_SWEEPER: list[Piece] = [
    ("straight", "a", 0.0),
    ("arc", 7.0, 70.0),
    ("straight", 6.0, 0.0),
    ("arc", 8.0, -40.0),
    ("straight", 4.0, 0.0),
    ("arc", 5.5, 100.0),
    ("straight", "b", 0.0),
    ("arc", 6.5, 90.0),
    ("straight", 20.0, 0.0),
    ("arc", 5.0, 60.0),
    ("arc", 8.0, -30.0),
    ("straight", 5.0, 0.0),
    ("arc", 6.0, 110.0),
]
SWEEPER_CONE_GAP_M = 0.45  # from the road edge to a cone's centre, outside each bend
SWEEPER_CONE_SPACING_M = 1.5


def sweeper_document() -> dict[str, Any]:
    return _open_document(
        "sweeper",
        "long fast sweeper on open ground: big-radius bends both ways, cones outside each bend",
        _SWEEPER,
        scattered=0,
    )


def bend_cones(
    track: Track, gap_m: float, spacing_m: float, min_curvature: float = 0.05
) -> np.ndarray:
    """Cones on the outside of every bend, `gap_m` beyond the road edge, one every
    `spacing_m` along the centre line, kept only where no other part of the road is near."""
    half = 0.5 * track.width_m
    cones = []
    for s_m in np.arange(0.0, track.length_m, spacing_m):
        index = int(np.searchsorted(track.cumulative_s, s_m, side="right") - 1)
        curvature = float(track.curvature[min(index, len(track.curvature) - 1)])
        if abs(curvature) < min_curvature:
            continue
        x, y, heading = track.point_at(s_m)
        side = -math.copysign(1.0, curvature)  # the outside of a left bend is the right
        offset = side * (half + gap_m)
        cone = np.array([x - offset * math.sin(heading), y + offset * math.cos(heading)])
        if abs(track.project(*cone).cross_track_m) < half + 0.5 * gap_m:
            continue  # another stretch of road passes here
        cones.append(cone)
    return np.array(cones).reshape(-1, 2)


# --- kart ----------------------------------------------------------------------------------
_KART: list[Piece] = [
    ("straight", "a", 0.0),
    ("arc", 1.13, 60.0),
    ("arc", 1.13, -60.0),
    ("arc", 1.15, 180.0),
    ("straight", 1.2, 0.0),
    ("arc", 1.29, -90.0),
    ("straight", "b", 0.0),
    ("arc", 1.13, 180.0),
    ("straight", 1.6, 0.0),
    ("arc", 1.23, -90.0),
    ("straight", 2.1, 0.0),
    ("arc", 1.35, 69.0),
    ("arc", 1.35, -69.0),
    ("arc", 1.14, 180.0),
    ("straight", 2.2, 0.0),
    ("arc", 1.21, -90.0),
    ("straight", 1.4, 0.0),
    ("arc", 1.05, 180.0),
    ("straight", 1.3, 0.0),
    ("arc", 1.33, -90.0),
]


def kart_document() -> dict[str, Any]:
    return _street_document(
        "kart",
        "tight walled kart track: 1-1.5 m bends, two hairpins and an esse, short straights",
        _KART,
    )


# --- hillclimb and paddock: hairpins on open ground ---------------------------------------
# Without walls a hairpin is marked only by the road's edges and the cones outside it, and
# the next leg of a zig-zag lies across the grass in plain view: a different picture from
# the walled hairpins of switchback and kart.
OPEN_HAIRPIN_CONES = 20  # scattered on the grass beyond the road, besides those on the bends

# hillclimb: the bottom straight heading +x, two wide lefts up the right-hand side onto the
# top straight heading -x, then five alternating hairpins zig-zag down, legs 2.5-2.8 m apart
# centre to centre (1.1-1.4 m of grass between the road edges).
_HILLCLIMB: list[Piece] = [
    ("straight", "a", 0.0),
    ("arc", 2.5, 90.0),
    ("straight", "b", 0.0),
    ("arc", 2.5, 90.0),
    ("straight", 9.0, 0.0),
    ("arc", 1.25, 180.0),
    ("straight", 5.0, 0.0),
    ("arc", 1.3, -180.0),
    ("straight", 5.0, 0.0),
    ("arc", 1.25, 180.0),
    ("straight", 3.0, 0.0),
    ("arc", 1.4, -180.0),
    ("straight", 3.0, 0.0),
    ("arc", 1.3, 180.0),
]

# paddock: a clockwise loop whose turn sequence was drawn as `sim_harness.heldout` draws
# (with its own random stream, not a held-out seed) and kept for its two switchbacks (pairs
# of opposite hairpins joined by 2.1-2.4 m) on open ground.
_PADDOCK: list[Piece] = [
    ("straight", "a", 0.0),
    ("straight", 3.37, 0.0),
    ("arc", 3.2, -90.0),
    ("straight", "b", 0.0),
    ("arc", 1.3, -180.0),
    ("straight", 2.38, 0.0),
    ("arc", 1.3, 180.0),
    ("straight", 3.38, 0.0),
    ("arc", 1.53, -90.0),
    ("straight", 3.59, 0.0),
    ("arc", 2.18, -45.0),
    ("straight", 1.26, 0.0),
    ("arc", 2.18, -45.0),
    ("straight", 4.28, 0.0),
    ("arc", 1.25, 180.0),
    ("straight", 2.13, 0.0),
    ("arc", 1.25, -180.0),
    ("straight", 3.34, 0.0),
    ("arc", 3.15, -90.0),
]


def _open_document(
    name: str,
    description: str,
    pieces: Sequence[Piece],
    cone_seed: int = 0,
    scattered: int = OPEN_HAIRPIN_CONES,
) -> dict[str, Any]:
    """Open ground (1.4 m road): cones outside every bend and `scattered` more on the grass."""
    from sim_harness.heldout import scattered_cones  # it builds on this module

    solved = solve_closure(pieces)
    centre = closed_centre_line(pieces)
    road = Track(name=name, centre_line=centre, width_m=OPEN_WIDTH_M)
    parts = [bend_cones(road, SWEEPER_CONE_GAP_M, SWEEPER_CONE_SPACING_M)]
    if scattered:
        parts.append(scattered_cones(road, np.random.default_rng(cone_seed), scattered))
    cones = np.vstack(parts)
    document = road.to_document()
    document["description"] = description
    document["cones"] = np.round(cones, 4).tolist()
    document["start_s_m"] = round(straight_midpoint_s(solved), 3)
    return document


def hillclimb_document() -> dict[str, Any]:
    return _open_document(
        "hillclimb",
        "open-ground hill climb: a back straight, then five alternating hairpins zig-zag "
        "down, cones on the grass",
        _HILLCLIMB,
        cone_seed=1,
    )


def paddock_document() -> dict[str, Any]:
    return _open_document(
        "paddock",
        "open-ground paddock circuit: two switchbacks of opposite hairpins, an esse and "
        "wide corners, clockwise, cones on the grass",
        _PADDOCK,
        cone_seed=2,
    )


SHIPPED_DESIGNS: dict[str, Callable[[], dict[str, Any]]] = {
    "switchback": switchback_document,
    "sweeper": sweeper_document,
    "kart": kart_document,
    "hillclimb": hillclimb_document,
    "paddock": paddock_document,
}


def write_track_document(document: dict[str, Any], path: str | Path) -> None:
    """A track document as the shipped files are written (one space of indent)."""
    write_text_atomic(Path(path), json.dumps(document, indent=1) + "\n")
