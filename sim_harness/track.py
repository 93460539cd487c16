"""Tracks: the file format (docs/tracks.md), the loader, and geometry queries.

A track is a centre line (polyline, closed or open) with a road width, walls (polylines,
either given point by point or as offsets of the centre line), cones (circles) and a start
line across the road at a distance along the centre line. Queries: progress along the
centre line and signed cross-track error (positive = left of the centre line, looking
along the direction of travel), on-track test, collision of a circle with walls/cones.

`load_track_file(path)` reads a track file; `sim_harness.track_loader.load_track(spec)`
also knows the shipped and the generated tracks by name.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mac_runtime.errors import UserError

FORMAT_VERSION = 1
SHIPPED_TRACKS = ("mini_monaco", "switchback", "sweeper", "kart", "hillclimb", "paddock")
DEFAULT_WALL_HEIGHT_M = 0.3
DEFAULT_CONE_RADIUS_M = 0.08
DEFAULT_CONE_HEIGHT_M = 0.22
_GRID_CELL_M = 1.0
_FIELD_RESOLUTION_M = 0.05
_KNOWN_KEYS = {
    "format",
    "name",
    "closed",
    "width_m",
    "centre_line",
    "walls",
    "wall_height_m",
    "cones",
    "cone_radius_m",
    "cone_height_m",
    "start_s_m",
    "description",
}


class TrackError(UserError):
    pass


@dataclass(frozen=True)
class Projection:
    """Where a point lies relative to the centre line."""

    s_m: float  # distance along the centre line of the nearest point
    cross_track_m: float  # signed lateral offset, positive = left of the direction of travel
    segment: int  # index of the nearest centre-line segment


class _SegmentGrid:
    """Uniform grid over the ground: cell -> indices of segments (or cones) near it, so
    point queries test a handful of candidates instead of every wall segment."""

    def __init__(self, starts: np.ndarray, ends: np.ndarray, margin_m: float) -> None:
        self.cells: dict[tuple[int, int], np.ndarray] = {}
        if len(starts) == 0:
            return
        low = np.floor((np.minimum(starts, ends) - margin_m) / _GRID_CELL_M).astype(int)
        high = np.floor((np.maximum(starts, ends) + margin_m) / _GRID_CELL_M).astype(int)
        buckets: dict[tuple[int, int], list[int]] = {}
        for index, ((x0, y0), (x1, y1)) in enumerate(zip(low, high, strict=True)):
            for cx in range(x0, x1 + 1):
                for cy in range(y0, y1 + 1):
                    buckets.setdefault((cx, cy), []).append(index)
        self.cells = {key: np.array(value) for key, value in buckets.items()}

    def candidates(self, x: float, y: float) -> np.ndarray | None:
        return self.cells.get((math.floor(x / _GRID_CELL_M), math.floor(y / _GRID_CELL_M)))


@dataclass(eq=False)  # numpy fields: compare geometry explicitly
class Track:
    name: str
    centre_line: np.ndarray  # (N, 2); for a closed track the last point repeats the first
    width_m: float
    closed: bool = True
    walls: list[np.ndarray] = field(default_factory=list)  # polylines (M, 2)
    cones: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    wall_height_m: float = DEFAULT_WALL_HEIGHT_M
    cone_radius_m: float = DEFAULT_CONE_RADIUS_M
    cone_height_m: float = DEFAULT_CONE_HEIGHT_M
    start_s_m: float = 0.0
    description: str = ""

    def __post_init__(self) -> None:
        points = np.asarray(self.centre_line, dtype=np.float64)
        if self.closed and np.linalg.norm(points[0] - points[-1]) > 1e-9:
            points = np.vstack([points, points[:1]])
        self.centre_line = points
        self.segment_vectors = np.diff(points, axis=0)
        self.segment_lengths = np.linalg.norm(self.segment_vectors, axis=1)
        if np.any(self.segment_lengths <= 1e-9):
            raise TrackError(f"track {self.name}: centre_line has repeated consecutive points")
        self.segment_directions = self.segment_vectors / self.segment_lengths[:, None]
        self.cumulative_s = np.concatenate([[0.0], np.cumsum(self.segment_lengths)])
        self.length_m = float(self.cumulative_s[-1])
        self.cones = np.asarray(self.cones, dtype=np.float64).reshape(-1, 2)
        self.walls = [np.asarray(wall, dtype=np.float64).reshape(-1, 2) for wall in self.walls]
        starts = [wall[:-1] for wall in self.walls]
        ends = [wall[1:] for wall in self.walls]
        self.wall_starts = np.vstack(starts) if starts else np.zeros((0, 2))
        self.wall_ends = np.vstack(ends) if ends else np.zeros((0, 2))
        # distance along each wall polyline at each segment start (for wall textures)
        along = []
        for wall in self.walls:
            lengths = np.linalg.norm(np.diff(wall, axis=0), axis=1)
            along.append(np.concatenate([[0.0], np.cumsum(lengths)[:-1]]))
        self.wall_along_m = np.concatenate(along) if along else np.zeros(0)
        self._wall_grid = _SegmentGrid(self.wall_starts, self.wall_ends, margin_m=0.5)
        self._cone_grid = _SegmentGrid(self.cones, self.cones, margin_m=0.5)
        self.curvature = _vertex_curvature(points, self.closed)
        # plain-float copy of the segments for the per-step projection of a moving car
        self._segment_table = [
            (float(sx), float(sy), float(dx), float(dy), float(length), float(start_s))
            for (sx, sy), (dx, dy), length, start_s in zip(
                points[:-1],
                self.segment_directions,
                self.segment_lengths,
                self.cumulative_s[:-1],
                strict=True,
            )
        ]
        self._clearance_field: tuple[np.ndarray, float, float] | None = None

    # --- centre line ---------------------------------------------------------------------
    def wrap_s(self, s_m: float) -> float:
        return s_m % self.length_m if self.closed else min(max(s_m, 0.0), self.length_m)

    def point_at(self, s_m: float) -> tuple[float, float, float]:
        """(x, y, heading) of the centre line at distance s_m."""
        s_m = self.wrap_s(s_m)
        index = int(np.searchsorted(self.cumulative_s, s_m, side="right") - 1)
        index = min(max(index, 0), len(self.segment_lengths) - 1)
        fraction = (s_m - self.cumulative_s[index]) / self.segment_lengths[index]
        x, y = self.centre_line[index] + fraction * self.segment_vectors[index]
        dx, dy = self.segment_directions[index]
        return float(x), float(y), math.atan2(dy, dx)

    def start_pose(self) -> tuple[float, float, float]:
        """Where a car starts: on the start line, facing the direction of travel."""
        return self.point_at(self.start_s_m)

    def project(self, x: float, y: float, hint: int | None = None, window: int = 40) -> Projection:
        """Nearest point of the centre line. Without `hint` every segment is searched; with
        `hint` (the segment of a previous projection, what a moving car has) the search
        walks from it to the nearest segment, at most `window` segments either way."""
        if hint is None:
            return self._project_all(x, y)
        table = self._segment_table
        count = len(table)
        best = hint % count
        best_squared, best_along, best_x, best_y = _segment_offset(table[best], x, y)
        for step in (1, -1):
            for _ in range(window):
                candidate = best + step
                if self.closed:
                    candidate %= count
                elif not 0 <= candidate < count:
                    break
                squared, along, offset_x, offset_y = _segment_offset(table[candidate], x, y)
                if squared >= best_squared:
                    break
                best, best_squared = candidate, squared
                best_along, best_x, best_y = along, offset_x, offset_y
        _, _, dx, dy, _, start_s = table[best]
        distance = math.sqrt(best_squared)
        lateral = dx * best_y - dy * best_x  # left of travel = positive
        cross_track = math.copysign(distance, lateral) if distance > 0 else 0.0
        return Projection(s_m=start_s + best_along, cross_track_m=cross_track, segment=best)

    def _project_all(self, x: float, y: float) -> Projection:
        starts = self.centre_line[:-1]
        directions = self.segment_directions
        relative_x = x - starts[:, 0]
        relative_y = y - starts[:, 1]
        along = np.clip(
            relative_x * directions[:, 0] + relative_y * directions[:, 1], 0, self.segment_lengths
        )
        nearest_x = relative_x - along * directions[:, 0]
        nearest_y = relative_y - along * directions[:, 1]
        segment = int(np.argmin(nearest_x * nearest_x + nearest_y * nearest_y))
        dx, dy = directions[segment]
        # left of travel = positive cross product of direction and offset
        lateral = dx * nearest_y[segment] - dy * nearest_x[segment]
        distance = math.hypot(nearest_x[segment], nearest_y[segment])
        cross_track = math.copysign(distance, lateral) if distance > 0 else 0.0
        return Projection(
            s_m=float(self.cumulative_s[segment] + along[segment]),
            cross_track_m=float(cross_track),
            segment=segment,
        )

    def on_track(self, x: float, y: float, hint: int | None = None) -> bool:
        """True when the point lies on the road (within width/2 of the centre line)."""
        return abs(self.project(x, y, hint).cross_track_m) <= 0.5 * self.width_m

    # --- obstacles -----------------------------------------------------------------------
    def wall_distance(self, x: float, y: float) -> float:
        """Distance from the point to the nearest wall (inf if none is within ~0.5 m)."""
        candidates = self._wall_grid.candidates(x, y)
        if candidates is None:
            return math.inf
        starts = self.wall_starts[candidates]
        vectors = self.wall_ends[candidates] - starts
        relative = np.array([x, y]) - starts
        squared = np.einsum("ij,ij->i", vectors, vectors)
        fraction = np.clip(np.einsum("ij,ij->i", relative, vectors) / squared, 0.0, 1.0)
        offsets = relative - fraction[:, None] * vectors
        return float(np.sqrt(np.min(np.einsum("ij,ij->i", offsets, offsets))))

    def cone_distance(self, x: float, y: float) -> float:
        """Distance from the point to the nearest cone's edge (inf if none is near)."""
        candidates = self._cone_grid.candidates(x, y)
        if candidates is None:
            return math.inf
        centres = self.cones[candidates]
        return float(np.min(np.hypot(centres[:, 0] - x, centres[:, 1] - y))) - self.cone_radius_m

    def collides(self, x: float, y: float, radius_m: float) -> bool:
        """True when a circle of radius_m at (x, y) touches a wall or a cone."""
        if self.clearance_lower_bound(x, y) > radius_m:
            return False
        return self.wall_distance(x, y) < radius_m or self.cone_distance(x, y) < radius_m

    def obstacle_distance(self, x: float, y: float) -> float:
        """Distance to the nearest wall or cone edge (inf if none is within ~0.5 m)."""
        return min(self.wall_distance(x, y), self.cone_distance(x, y))

    def clearance_lower_bound(self, x: float, y: float) -> float:
        """A cheap lower bound of `obstacle_distance` from a precomputed distance field
        (0 where the field does not reach): far from everything, no exact test is needed."""
        if self._clearance_field is None:
            self._clearance_field = self._build_clearance_field()
        field, x_min, y_min = self._clearance_field
        column = int((x - x_min) / _FIELD_RESOLUTION_M)
        row = int((y - y_min) / _FIELD_RESOLUTION_M)
        if not (0 <= row < field.shape[0] and 0 <= column < field.shape[1]):
            return 0.0
        return float(field[row, column])

    def _build_clearance_field(self) -> tuple[np.ndarray, float, float]:
        import cv2

        x_min, y_min, x_max, y_max = self.bounds(margin_m=1.0)
        columns = int(math.ceil((x_max - x_min) / _FIELD_RESOLUTION_M)) + 1
        rows = int(math.ceil((y_max - y_min) / _FIELD_RESOLUTION_M)) + 1
        free = np.full((rows, columns), 255, dtype=np.uint8)
        shift = 4
        scale = (1 << shift) / _FIELD_RESOLUTION_M
        origin = np.array([x_min, y_min])
        for wall in self.walls:
            points = np.round((wall - origin) * scale).astype(np.int32)
            cv2.polylines(free, [points], False, 0, 1, cv2.LINE_8, shift)
        for cone in self.cones:
            centre = tuple(int(v) for v in np.round((cone - origin) * scale))
            cv2.circle(
                free, centre, int(round(self.cone_radius_m * scale)), 0, -1, cv2.LINE_8, shift
            )
        distance = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        # a point anywhere in a cell is within one cell diagonal of its sample; the drawn
        # obstacles are within half a cell of the true ones
        bound = np.maximum(distance * _FIELD_RESOLUTION_M - 2.0 * _FIELD_RESOLUTION_M, 0.0)
        return bound.astype(np.float32), x_min, y_min

    def bounds(self, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of everything on the track, plus margin."""
        parts = [self.centre_line, self.cones] + self.walls
        points = np.vstack([p for p in parts if len(p)])
        half = 0.5 * self.width_m
        x_min, y_min = points.min(axis=0) - half - margin_m
        x_max, y_max = points.max(axis=0) + half + margin_m
        return float(x_min), float(y_min), float(x_max), float(y_max)

    # --- file format -----------------------------------------------------------------------
    def to_document(self) -> dict[str, Any]:
        """The JSON document of this track (walls written out point by point)."""
        points = self.centre_line[:-1] if self.closed else self.centre_line
        return {
            "format": FORMAT_VERSION,
            "name": self.name,
            "description": self.description,
            "closed": self.closed,
            "width_m": self.width_m,
            "centre_line": np.round(points, 4).tolist(),
            "walls": [{"points": np.round(wall, 4).tolist()} for wall in self.walls],
            "wall_height_m": self.wall_height_m,
            "cones": np.round(self.cones, 4).tolist(),
            "cone_radius_m": self.cone_radius_m,
            "cone_height_m": self.cone_height_m,
            "start_s_m": self.start_s_m,
        }


def _segment_offset(
    segment: tuple[float, float, float, float, float, float], x: float, y: float
) -> tuple[float, float, float, float]:
    """(squared distance, distance along, offset x, offset y) of a point from a segment."""
    start_x, start_y, dx, dy, length, _ = segment
    relative_x, relative_y = x - start_x, y - start_y
    along = relative_x * dx + relative_y * dy
    along = 0.0 if along < 0.0 else length if along > length else along
    offset_x, offset_y = relative_x - along * dx, relative_y - along * dy
    return offset_x * offset_x + offset_y * offset_y, along, offset_x, offset_y


def _vertex_curvature(points: np.ndarray, closed: bool) -> np.ndarray:
    """Signed curvature at each vertex from the turn angle over the neighbouring segments."""
    vectors = np.diff(points, axis=0)
    headings = np.arctan2(vectors[:, 1], vectors[:, 0])
    lengths = np.linalg.norm(vectors, axis=1)
    if closed:
        previous_heading = np.roll(headings, 1)
        previous_length = np.roll(lengths, 1)
    else:
        previous_heading = np.concatenate([headings[:1], headings[:-1]])
        previous_length = np.concatenate([lengths[:1], lengths[:-1]])
    turn = np.angle(np.exp(1j * (headings - previous_heading)))
    curvature = turn / (0.5 * (lengths + previous_length))
    return np.concatenate([curvature, curvature[:1] if closed else curvature[-1:]])


def offset_polyline(points: np.ndarray, offset_m: float, closed: bool) -> np.ndarray:
    """The curve at a constant signed lateral offset (positive = left) of a polyline,
    through the vertices along the averaged normals (mitred)."""
    points = np.asarray(points, dtype=np.float64)
    if closed and np.linalg.norm(points[0] - points[-1]) < 1e-9:
        points = points[:-1]
    if closed:
        forward = np.roll(points, -1, axis=0) - points
        backward = points - np.roll(points, 1, axis=0)
    else:
        forward = np.vstack([points[1:] - points[:-1], points[-1:] - points[-2:-1]])
        backward = np.vstack([points[1:2] - points[:1], points[1:] - points[:-1]])
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    backward /= np.linalg.norm(backward, axis=1, keepdims=True)
    tangent = forward + backward
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    # mitre: keep the offset distance to both adjacent segments
    cos_half = np.clip(np.einsum("ij,ij->i", tangent, forward), 0.3, 1.0)
    result = points + normal * (offset_m / cos_half)[:, None]
    if closed:
        result = np.vstack([result, result[:1]])
    return result


# --- loading -----------------------------------------------------------------------------
def _points(value: Any, where: str, minimum: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TrackError(f"{where}: expected a list of [x, y] pairs in metres") from None
    if array.ndim != 2 or array.shape[1] != 2 or len(array) < minimum:
        raise TrackError(f"{where}: expected at least {minimum} [x, y] pairs in metres")
    if not np.all(np.isfinite(array)):
        raise TrackError(f"{where}: coordinates must be finite numbers")
    return array


def _number(document: dict, key: str, where: str, default: float | None = None) -> float:
    if key not in document:
        if default is None:
            raise TrackError(f"{where}: missing required field {key!r}")
        return default
    value = document[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TrackError(f"{where}: {key} must be a number, got {value!r}")
    return float(value)


def track_from_document(document: Any, where: str) -> Track:
    """Validate a parsed track document; every problem is a one-line TrackError."""
    if not isinstance(document, dict):
        raise TrackError(f"{where}: a track file is one JSON object (see docs/tracks.md)")
    unknown = sorted(set(document) - _KNOWN_KEYS)
    if unknown:
        raise TrackError(f"{where}: unknown field {unknown[0]!r}; see docs/tracks.md")
    version = document.get("format", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise TrackError(f"{where}: format {version!r} not supported (this version reads 1)")
    if "centre_line" not in document:
        raise TrackError(f"{where}: missing required field 'centre_line'")
    closed = document.get("closed", True)
    if not isinstance(closed, bool):
        raise TrackError(f"{where}: closed must be true or false")
    centre = _points(document["centre_line"], f"{where}: centre_line", 3)
    width = _number(document, "width_m", where)
    if width <= 0:
        raise TrackError(f"{where}: width_m must be > 0, got {width}")
    walls = []
    raw_walls = document.get("walls", [])
    if not isinstance(raw_walls, list):
        raise TrackError(f"{where}: walls must be a list")
    for number, wall in enumerate(raw_walls):
        wall_where = f"{where}: walls[{number}]"
        if not isinstance(wall, dict) or set(wall) not in (
            {"points"},
            {"points", "closed"},
            {"offset_m"},
        ):
            raise TrackError(
                f'{wall_where}: expected {{"points": [[x, y], ...], "closed": false}} '
                'or {"offset_m": d}'
            )
        if "points" in wall:
            if not isinstance(wall.get("closed", False), bool):
                raise TrackError(f"{wall_where}.closed: expected true or false")
            points = _points(wall["points"], f"{wall_where}.points", 2)
            if wall.get("closed", False):
                points = np.vstack([points, points[:1]])
            walls.append(points)
        else:
            offset = _number(wall, "offset_m", wall_where)
            if abs(offset) <= 0.5 * width:
                raise TrackError(
                    f"{wall_where}: offset_m {offset} puts the wall on the road "
                    f"(|offset| must exceed width_m/2 = {0.5 * width})"
                )
            walls.append(offset_polyline(centre, offset, closed))
    cones = _points(document.get("cones", []) or np.zeros((0, 2)), f"{where}: cones", 0)
    name = document.get("name", Path(where).stem)
    if not isinstance(name, str):
        raise TrackError(f"{where}: name must be a string")
    try:
        track = Track(
            name=name,
            centre_line=centre,
            width_m=width,
            closed=closed,
            walls=walls,
            cones=cones,
            wall_height_m=_number(document, "wall_height_m", where, DEFAULT_WALL_HEIGHT_M),
            cone_radius_m=_number(document, "cone_radius_m", where, DEFAULT_CONE_RADIUS_M),
            cone_height_m=_number(document, "cone_height_m", where, DEFAULT_CONE_HEIGHT_M),
            start_s_m=_number(document, "start_s_m", where, 0.0),
            description=str(document.get("description", "")),
        )
    except TrackError as error:
        raise TrackError(f"{where}: {error}") from None
    if not 0 <= track.start_s_m < track.length_m:
        raise TrackError(f"{where}: start_s_m must lie in [0, {track.length_m:.2f}) m")
    return track


def load_track_file(path: str | Path) -> Track:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrackError(
            f"{path}: no such track file; use {', '.join(SHIPPED_TRACKS)}, generated[:SEED] "
            "or a JSON file (docs/tracks.md)"
        ) from None
    except (OSError, UnicodeDecodeError) as error:
        raise TrackError(f"{path}: cannot read ({error})") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise TrackError(
            f"{path}: not valid JSON (line {error.lineno}, column {error.colno}: {error.msg})"
        ) from None
    return track_from_document(document, str(path))
