"""A pinhole RGB-D camera for the simulated car, fast enough for a CPU in a CI job.

Geometry: car frame x forward, y left, z up; the camera sits `mount_height_m` above the
ground, `mount_forward_m` ahead of the car's centre, looking forward and `pitch_down_deg`
down, no roll. Image pixel (u, v) (u to the right, v down) has the camera-frame ray
(u', v', 1) with u' = (u - cx) / f, v' = (v - cy) / f; in the car frame that ray is
    (cos p - v' sin p,  -u',  -sin p - v' cos p)        (p = pitch down)
and a point at parameter t along it has z-depth (distance along the optical axis) t.
Depth is z-depth in metres, as RGB-D cameras report it, clipped to `max_range_m`; the sky
reads max_range_m.

How a frame is made (all numpy, no per-pixel Python):
1. Floor: with no roll, each image row below the horizon meets the ground at a fixed
   distance, so the ground points of all floor pixels relative to the car are
   precomputed once. Per frame they are rotated and shifted to the car's pose and looked
   up in a top-down material map rasterised once per track (road texture, lane
   markings, start line, grass).
2. Walls and cones: per image column, a 2-D ray cast on the ground plane finds the nearest
   wall segment and the nearest cone. Per pixel, the exact intersection of the pixel's
   ray with that wall's vertical plane (or the cone's front surface) gives depth and
   height; pixels whose hit lies between the ground and the obstacle's top show it.
3. Composite by depth; optional lighting/colour variation (a per-channel gain), drawn
   from a generator seeded with (seed, frame sequence), so the same seed gives the same
   frames in any order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim_harness.track import Track, offset_polyline

_SKY_TOP = np.array([90, 140, 215], dtype=np.float32)
_SKY_HORIZON = np.array([200, 220, 240], dtype=np.float32)
_FAR_GROUND = np.array([110, 135, 95], dtype=np.uint8)
_GRASS = np.array([70, 125, 60], dtype=np.int16)
_ASPHALT = np.array([85, 85, 90], dtype=np.int16)
_LANE_WHITE = (235, 235, 235)
_LANE_YELLOW = (230, 200, 40)
_WALL_COLOURS = np.array([[200, 40, 40], [235, 235, 235]], dtype=np.float32)  # alternating
_WALL_PANEL_M = 0.5
_CONE_ORANGE = np.array([250, 110, 20], dtype=np.float32)
_CONE_WHITE = np.array([245, 245, 245], dtype=np.float32)
_FLOOR_LIMIT_M = 60.0


@dataclass(frozen=True)
class CameraConfig:
    width: int = 160
    height: int = 120
    horizontal_fov_deg: float = 80.0
    mount_height_m: float = 0.2
    mount_forward_m: float = 0.08
    pitch_down_deg: float = 12.0
    max_range_m: float = 10.0
    map_resolution_m: float = 0.02
    variation: bool = False  # lighting and colour vary per frame (seeded)
    variation_strength: float = 0.15

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError("camera width and height must be >= 8 pixels")
        if not 10.0 <= self.horizontal_fov_deg <= 170.0:
            raise ValueError("horizontal_fov_deg must lie in 10-170")
        if self.mount_height_m <= 0 or self.max_range_m <= 0 or self.map_resolution_m <= 0:
            raise ValueError("mount_height_m, max_range_m and map_resolution_m must be > 0")
        if not -80.0 <= self.pitch_down_deg <= 80.0:
            raise ValueError("pitch_down_deg must lie in -80..80")

    @property
    def focal_px(self) -> float:
        return 0.5 * self.width / math.tan(math.radians(0.5 * self.horizontal_fov_deg))


class Camera:
    """Renders (rgb uint8 H x W x 3, depth float32 H x W metres) for a car pose."""

    def __init__(self, track: Track, config: CameraConfig | None = None, seed: int = 0) -> None:
        self.track = track
        self.config = config if config is not None else CameraConfig()
        self.seed = seed
        self._setup_rays()
        self._rasterise_map()
        self._setup_obstacles()

    # --- one-time setup ------------------------------------------------------------------
    def _setup_rays(self) -> None:
        config = self.config
        width, height, focal = config.width, config.height, config.focal_px
        pitch = math.radians(config.pitch_down_deg)
        u = (np.arange(width) - 0.5 * (width - 1)) / focal
        v = (np.arange(height) - 0.5 * (height - 1)) / focal
        self._forward = (math.cos(pitch) - v * math.sin(pitch)).astype(np.float32)  # per row
        self._left = (-u).astype(np.float32)  # per column
        self._up = (-math.sin(pitch) - v * math.cos(pitch)).astype(np.float32)  # per row
        # Column rays for the 2-D casts: the azimuth of each column's optical-axis pixel.
        column = np.stack([np.full(width, math.cos(pitch)), -u], axis=1)
        self._column_directions = column / np.linalg.norm(column, axis=1, keepdims=True)
        # Floor: rows whose rays go down and meet the ground within _FLOOR_LIMIT_M.
        height_m = config.mount_height_m
        with np.errstate(divide="ignore"):
            floor_t = np.where(self._up < 0, height_m / -self._up, np.inf)
        floor_rows = np.nonzero(floor_t <= _FLOOR_LIMIT_M)[0]
        self._floor_row = int(floor_rows[0]) if len(floor_rows) else height
        rows = slice(self._floor_row, height)
        t = floor_t[rows][:, None]
        # Ground point of pixel (u, v) relative to the camera, car frame, homogeneous:
        # [forward, left, 1] ~ M K^-1 [u, v, 1]  (a homography: the ground is a plane).
        sin_pitch, cos_pitch = math.sin(pitch), math.cos(pitch)
        inverse_intrinsics = np.array(
            [
                [1.0 / focal, 0.0, -0.5 * (width - 1) / focal],
                [0.0, 1.0 / focal, -0.5 * (height - 1) / focal],
                [0.0, 0.0, 1.0],
            ]
        )
        ground_from_ray = np.array(
            [
                [0.0, -height_m * sin_pitch, height_m * cos_pitch],
                [-height_m, 0.0, 0.0],
                [0.0, cos_pitch, sin_pitch],
            ]
        )
        row_shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, self._floor_row], [0.0, 0.0, 1.0]])
        self._ground_from_pixel = ground_from_ray @ inverse_intrinsics @ row_shift
        # base depth: floor rows at their ground distance, everything else at max range
        depth = np.full((height, width), config.max_range_m, dtype=np.float32)
        depth[rows] = np.minimum(t, config.max_range_m)
        self._base_depth = depth
        # sky gradient above the horizon, haze between the horizon and the floor limit
        sky = np.empty((height, width, 3), dtype=np.uint8)
        horizon = np.nonzero(self._up < 0)[0]
        horizon_row = int(horizon[0]) if len(horizon) else height
        for row in range(height):
            if row < horizon_row:
                mix = row / max(1, horizon_row)
                sky[row] = np.round(_SKY_TOP + mix * (_SKY_HORIZON - _SKY_TOP)).astype(np.uint8)
            else:
                sky[row] = _FAR_GROUND
        self._base_rgb = sky

    def _rasterise_map(self) -> None:
        """Top-down material map of the track, in RGB, one pixel per map_resolution_m."""
        track, resolution = self.track, self.config.map_resolution_m
        rng = np.random.default_rng([self.seed, 0x3A9])
        x_min, y_min, x_max, y_max = track.bounds(margin_m=3.0)
        columns = int(math.ceil((x_max - x_min) / resolution)) + 1
        rows = int(math.ceil((y_max - y_min) / resolution)) + 1
        self._map_origin = (x_min, y_min)
        self._map_shape = (rows, columns)
        grass_tint = _GRASS
        asphalt_tint = _ASPHALT
        if self.config.variation:  # a per-seed look of the place
            grass_tint = _GRASS + rng.integers(-15, 16, 3).astype(np.int16)
            asphalt_tint = _ASPHALT + rng.integers(-12, 13, 1).astype(np.int16)
        # texture: +-12 levels of noise on grass, +-6 on asphalt (uint8 throughout: the
        # tints keep every sum inside 0..255, so nothing wraps)
        noise = rng.integers(0, 25, (rows, columns), dtype=np.uint8)
        ground = np.empty((rows, columns, 3), dtype=np.uint8)
        asphalt = np.empty((rows, columns, 3), dtype=np.uint8)
        half_noise = noise // 2
        for channel in range(3):
            np.add(noise, np.uint8(grass_tint[channel] - 12), out=ground[:, :, channel])
            np.add(half_noise, np.uint8(asphalt_tint[channel] - 6), out=asphalt[:, :, channel])
        shift = 4  # sub-pixel precision for cv2 drawing
        scale = (1 << shift) / resolution

        def pixels(points: np.ndarray) -> np.ndarray:
            return np.round((points - np.array([x_min, y_min])) * scale).astype(np.int32)

        def thickness(metres: float) -> int:
            return max(1, int(round(metres / resolution)))

        road = np.zeros((rows, columns), dtype=np.uint8)
        centre = track.centre_line
        cv2.polylines(
            road, [pixels(centre)], track.closed, 255, thickness(track.width_m), cv2.LINE_8, shift
        )
        np.copyto(ground, asphalt, where=(road > 0)[:, :, None])
        # lane markings: solid white edges, dashed yellow centre line, white start line
        edge = 0.5 * track.width_m - 0.05
        for side in (edge, -edge):
            line = offset_polyline(centre, side, track.closed)
            cv2.polylines(
                ground,
                [pixels(line)],
                track.closed,
                _LANE_WHITE,
                thickness(0.04),
                cv2.LINE_8,
                shift,
            )
        dash_m = 0.3
        s_values = np.arange(0.0, track.length_m, dash_m)
        for start_s in s_values[::2]:
            dash = np.array([track.point_at(s)[:2] for s in (start_s, start_s + dash_m)])
            cv2.polylines(
                ground, [pixels(dash)], False, _LANE_YELLOW, thickness(0.03), cv2.LINE_8, shift
            )
        x, y, heading = track.start_pose()
        normal = np.array([-math.sin(heading), math.cos(heading)]) * 0.5 * track.width_m
        start_line = np.array([[x, y] + normal, [x, y] - normal])
        cv2.polylines(
            ground, [pixels(start_line)], False, _LANE_WHITE, thickness(0.12), cv2.LINE_8, shift
        )
        self._map = ground

    def _setup_obstacles(self) -> None:
        """Wall segments for the ray casts: each wall polyline simplified to within 1 cm
        (straights become one segment), with the distance along the wall for texturing."""
        starts, vectors, along = [], [], []
        for wall in self.track.walls:
            simplified = (
                cv2.approxPolyDP(wall.astype(np.float32).reshape(-1, 1, 2), 0.01, False)
                .reshape(-1, 2)
                .astype(np.float64)
            )
            if len(simplified) < 2:
                continue
            segment_vectors = np.diff(simplified, axis=0)
            lengths = np.linalg.norm(segment_vectors, axis=1)
            starts.append(simplified[:-1])
            vectors.append(segment_vectors)
            along.append(np.concatenate([[0.0], np.cumsum(lengths)[:-1]]))
        self._wall_starts = np.vstack(starts) if starts else np.zeros((0, 2))
        self._wall_vectors = np.vstack(vectors) if vectors else np.zeros((0, 2))
        self._wall_along = np.concatenate(along) if along else np.zeros(0)
        lengths = np.linalg.norm(self._wall_vectors, axis=1)
        self._wall_lengths = lengths
        self._wall_ends = self._wall_starts + self._wall_vectors
        self._wall_midpoints = self._wall_starts + 0.5 * self._wall_vectors
        self._wall_reach = (self.config.max_range_m + 0.5 * lengths) ** 2
        safe = np.where(lengths > 0, lengths, 1.0)
        # unit normals of each wall's vertical plane
        self._wall_normals = np.stack(
            [-self._wall_vectors[:, 1] / safe, self._wall_vectors[:, 0] / safe], axis=1
        )
        self._cones = self.track.cones

    # --- per frame -----------------------------------------------------------------------
    def render(
        self, x: float, y: float, yaw: float, sequence: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """The view of a car at (x, y) with heading yaw. `sequence` seeds the variation."""
        config = self.config
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        camera_x = x + config.mount_forward_m * cos_yaw
        camera_y = y + config.mount_forward_m * sin_yaw
        rgb = self._base_rgb.copy()
        depth = self._base_depth.copy()
        self._render_floor(rgb, camera_x, camera_y, cos_yaw, sin_yaw)
        world_directions = self._column_directions @ np.array(
            [[cos_yaw, sin_yaw], [-sin_yaw, cos_yaw]]
        )
        layers = []
        wall = self._cast_walls(camera_x, camera_y, world_directions)
        if wall is not None:
            layers.append(wall)
        cone = self._cast_cones(camera_x, camera_y, world_directions, cos_yaw, sin_yaw)
        if cone is not None:
            layers.append(cone)
        for normal_local, numerator, top, colours in layers:
            self._draw_vertical(rgb, depth, normal_local, numerator, top, colours, cos_yaw, sin_yaw)
        np.minimum(depth, config.max_range_m, out=depth)
        if config.variation:
            rgb = self._vary(rgb, sequence)
        return rgb, depth

    def _render_floor(
        self, rgb: np.ndarray, camera_x: float, camera_y: float, cos_yaw: float, sin_yaw: float
    ) -> None:
        height = self.config.height
        if self._floor_row >= height:
            return
        resolution = self.config.map_resolution_m
        # map pixel <- world <- car-frame ground point <- image pixel
        map_from_world = np.array(
            [
                [1.0 / resolution, 0.0, -self._map_origin[0] / resolution],
                [0.0, 1.0 / resolution, -self._map_origin[1] / resolution],
                [0.0, 0.0, 1.0],
            ]
        )
        world_from_car = np.array(
            [[cos_yaw, -sin_yaw, camera_x], [sin_yaw, cos_yaw, camera_y], [0.0, 0.0, 1.0]]
        )
        homography = map_from_world @ world_from_car @ self._ground_from_pixel
        cv2.warpPerspective(
            self._map,
            homography,
            (self.config.width, height - self._floor_row),
            dst=rgb[self._floor_row :],
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=tuple(int(c) for c in _FAR_GROUND),
        )

    def _cast_walls(self, camera_x: float, camera_y: float, directions: np.ndarray):  # noqa: ANN202
        if len(self._wall_starts) == 0:
            return None
        offset_x = self._wall_midpoints[:, 0] - camera_x
        offset_y = self._wall_midpoints[:, 1] - camera_y
        # in range, and not wholly behind the camera
        cos_yaw, sin_yaw = directions[len(directions) // 2]
        start_ahead = (self._wall_starts[:, 0] - camera_x) * cos_yaw + (
            self._wall_starts[:, 1] - camera_y
        ) * sin_yaw
        end_ahead = (self._wall_ends[:, 0] - camera_x) * cos_yaw + (
            self._wall_ends[:, 1] - camera_y
        ) * sin_yaw
        near = np.nonzero(
            (offset_x * offset_x + offset_y * offset_y < self._wall_reach)
            & ((start_ahead > 0) | (end_ahead > 0))
        )[0]
        if len(near) == 0:
            return None
        starts = self._wall_starts[near]
        vectors = self._wall_vectors[near]
        to_start_x = starts[:, 0] - camera_x
        to_start_y = starts[:, 1] - camera_y
        direction_x = directions[:, 0:1]
        direction_y = directions[:, 1:2]
        # ray camera + t d meets segment start + s e:  t = (w x e) / (d x e), s = (w x d) / (d x e)
        denominator = direction_x * vectors[:, 1] - direction_y * vectors[:, 0]
        w_cross_e = to_start_x * vectors[:, 1] - to_start_y * vectors[:, 0]
        w_cross_d = to_start_x * direction_y - to_start_y * direction_x
        with np.errstate(divide="ignore", invalid="ignore"):
            inverse = 1.0 / denominator
            distance = w_cross_e * inverse
            along = w_cross_d * inverse
        hit = (distance > 1e-3) & (along >= 0.0) & (along <= 1.0)
        distance = np.where(hit, distance, np.inf)
        best = np.argmin(distance, axis=1)
        columns = np.arange(len(best))
        best_distance = distance[columns, best]
        visible = np.isfinite(best_distance)
        if not visible.any():
            return None
        segment = near[best]
        normals = self._wall_normals[segment]
        # the wall's vertical plane n . p = n . start; numerator = n . (start - camera)
        numerator = normals[:, 0] * to_start_x[best] + normals[:, 1] * to_start_y[best]
        # orient each normal away from the camera (numerator > 0), as _row_span expects
        facing = np.where(numerator < 0, -1.0, 1.0)
        normals = normals * facing[:, None]
        numerator = numerator * facing
        along_m = self._wall_along[segment] + along[columns, best] * self._wall_lengths[segment]
        panel = (np.floor(along_m / _WALL_PANEL_M).astype(np.int64)) % 2
        colours = _WALL_COLOURS[panel] * (1.0 - 0.04 * np.minimum(best_distance, 10.0))[:, None]
        top = np.where(visible, self.track.wall_height_m, -1.0)
        return normals, numerator, top, colours

    def _cast_cones(  # noqa: ANN202
        self,
        camera_x: float,
        camera_y: float,
        directions: np.ndarray,
        cos_yaw: float,
        sin_yaw: float,
    ):
        if len(self._cones) == 0:
            return None
        offset_x = self._cones[:, 0] - camera_x
        offset_y = self._cones[:, 1] - camera_y
        ahead = offset_x * cos_yaw + offset_y * sin_yaw
        radius = self.track.cone_radius_m
        near = np.nonzero(
            (ahead > -radius) & (offset_x**2 + offset_y**2 < (self.config.max_range_m + 1) ** 2)
        )[0]
        if len(near) == 0:
            return None
        offset_x, offset_y = offset_x[near], offset_y[near]
        direction_x = directions[:, 0:1]
        direction_y = directions[:, 1:2]
        along = offset_x * direction_x + offset_y * direction_y  # (W, C)
        perpendicular = np.abs(offset_x * direction_y - offset_y * direction_x)
        hit = (perpendicular < radius) & (along > 0)
        surface = along - np.sqrt(np.maximum(radius * radius - perpendicular**2, 0.0))
        surface = np.where(hit, surface, np.inf)
        best = np.argmin(surface, axis=1)
        columns = np.arange(len(best))
        best_distance = surface[columns, best]
        visible = np.isfinite(best_distance)
        if not visible.any():
            return None
        # front surface as a vertical plane facing the column's ray
        normals = directions
        numerator = np.where(visible, best_distance, 1.0)
        edge = perpendicular[columns, best] / radius
        top = np.where(visible, self.track.cone_height_m * (1.0 - edge), -1.0)
        shade = (1.0 - 0.35 * edge * edge)[:, None]
        colours = np.stack([_CONE_ORANGE, _CONE_WHITE])[None, :, :] * shade[:, :, None]
        return normals, numerator, top, colours

    def _draw_vertical(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        normals: np.ndarray,
        numerator: np.ndarray,
        top: np.ndarray,
        colours: np.ndarray,
        cos_yaw: float,
        sin_yaw: float,
    ) -> None:
        """Per pixel: where the pixel's ray meets the column's vertical plane, and whether
        that point lies between the ground and `top` and nearer than what is drawn.

        Only the columns with something in them are computed, and only the rows between
        the obstacle's lowest and highest image rows (solved in closed form per column:
        the height along a column is a ratio of linear functions of the row)."""
        visible = np.nonzero(top > 0)[0]
        if len(visible) == 0:
            return
        # a slice, not an index array: views instead of gathers (hidden columns in the
        # range have top < 0 and so show nothing)
        columns = slice(int(visible[0]), int(visible[-1]) + 1)
        # the plane's normal in the car frame: n_local = R(-yaw) n
        normal_forward, normal_left = self._to_car(normals[columns], cos_yaw, sin_yaw)
        lateral = normal_left * self._left[columns]
        numerator = numerator[columns]
        top = top[columns]
        first_row, last_row = self._row_span(normal_forward, lateral, numerator, top)
        if first_row > last_row:
            return
        rows = slice(first_row, last_row + 1)
        denominator = self._forward[rows, None] * normal_forward.astype(np.float32)[None, :]
        denominator += lateral.astype(np.float32)[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = numerator.astype(np.float32)[None, :] / denominator
        height = t * self._up[rows, None]
        height += np.float32(self.config.mount_height_m)
        depth_block = depth[rows, columns]
        shown = (t > 0) & (height >= 0) & (height <= top.astype(np.float32)[None, :])
        shown &= t < depth_block
        if not shown.any():
            return
        depth[rows, columns] = np.where(shown, t, depth_block)
        if colours.ndim == 2:  # one colour per column
            image = colours[columns].astype(np.uint8)[None, :, :]
        else:  # cones: orange with a white band at mid-height
            cone_height = self.track.cone_height_m
            band = (height > 0.45 * cone_height) & (height < 0.65 * cone_height)
            block_colours = colours[columns].astype(np.uint8)
            image = np.where(band[:, :, None], block_colours[None, :, 1], block_colours[None, :, 0])
        rgb[rows, columns] = np.where(shown[:, :, None], image, rgb[rows, columns])

    def _row_span(
        self,
        normal_forward: np.ndarray,
        lateral: np.ndarray,
        numerator: np.ndarray,
        top: np.ndarray,
    ) -> tuple[int, int]:
        """Image rows spanned by heights 0..top on each column's plane (padded by 2)."""
        config = self.config
        pitch = math.radians(config.pitch_down_deg)
        sin_pitch, cos_pitch = math.sin(pitch), math.cos(pitch)
        mount = config.mount_height_m
        candidates = []
        # height(v') = z  <=>  (h - z)(a cos p + b) - num sin p = v' ((h - z) a sin p + num cos p)
        for level in (np.zeros_like(top), top):
            above = mount - level
            divisor = above * normal_forward * sin_pitch + numerator * cos_pitch
            if np.any(divisor <= 1e-9):  # the level is out of reach or wraps: no shortcut
                return 0, config.height - 1
            v = (above * (normal_forward * cos_pitch + lateral) - numerator * sin_pitch) / divisor
            candidates.append(v * config.focal_px + 0.5 * (config.height - 1))
        rows = np.concatenate(candidates)
        if not np.all(np.isfinite(rows)):
            return 0, config.height - 1
        first = max(0, int(math.floor(rows.min())) - 2)
        last = min(config.height - 1, int(math.ceil(rows.max())) + 2)
        return first, last

    @staticmethod
    def _to_car(
        normals: np.ndarray, cos_yaw: float, sin_yaw: float
    ) -> tuple[np.ndarray, np.ndarray]:
        forward = normals[:, 0] * cos_yaw + normals[:, 1] * sin_yaw
        left = -normals[:, 0] * sin_yaw + normals[:, 1] * cos_yaw
        return forward, left

    def _vary(self, rgb: np.ndarray, sequence: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, sequence, 0x11])
        strength = self.config.variation_strength
        gain = 1.0 + strength * rng.uniform(-1.0, 1.0) + 0.3 * strength * rng.uniform(-1, 1, 3)
        table = np.clip(np.arange(256)[:, None] * gain[None, :], 0, 255).astype(np.uint8)
        return cv2.LUT(rgb, table.reshape(256, 1, 3))
