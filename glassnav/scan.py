"""Depth image -> 2D scan in the world frame, as depthimage_to_laserscan does, but pose-aware.

Each image column (sampled every ``depth_stride`` pixels) gives at most one ray on the floor plane:
its endpoint is the nearest point inside the obstacle height band, and its free length is how far the
column's rays stay inside the band before hitting something, leaving the band (floor, ceiling) or
reaching the raytrace range. This keeps a 640 x 480 frame to a few hundred rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glassnav.config import CameraConfig, GridConfig


@dataclass(frozen=True)
class Scan:
    sensor_xy_m: np.ndarray  # (2,) camera origin on the floor plane, world frame
    end_xy_m: np.ndarray  # (R, 2) end of each ray's free stretch, world frame
    hit: np.ndarray  # (R,) bool, the end is an obstacle (mark it) rather than a free end
    valid_fraction: float  # share of sampled pixels with usable depth


class ScanExtractor:
    """Caches the per-pixel ray directions for one image size."""

    def __init__(self, camera: CameraConfig, config: GridConfig):
        self.camera, self.config = camera, config
        s = config.depth_stride
        # Camera rays (a(u), b(v), 1): a depends on the column only, b on the row only.
        self._a = ((np.arange(0, camera.width, s) - camera.cx) / camera.fx).astype(np.float32)[None, :]
        self._b = ((np.arange(0, camera.height, s) - camera.cy) / camera.fy).astype(np.float32)[:, None]

    def extract(self, depth_m: np.ndarray, world_from_camera: np.ndarray) -> Scan:
        """``depth_m``: (H, W) float32 metres along camera z, 0 = no depth."""
        cfg, s = self.config, self.config.depth_stride
        z = np.ascontiguousarray(depth_m[::s, ::s], dtype=np.float32)
        valid = (z > 0) & (z >= self.camera.min_depth_m) & (z <= self.camera.max_depth_m)  # 0 = no depth, whatever the minimum
        r = world_from_camera[:3, :3].astype(np.float32)
        origin = world_from_camera[:3, 3]
        # Point minus sensor origin, world frame, per component: z * (R @ (a, b, 1)).
        ox, oy, oz = ((r[k, 0] * self._a + r[k, 1] * self._b + r[k, 2]) * z for k in range(3))
        height = oz + np.float32(origin[2])
        range_xy = np.sqrt(ox * ox + oy * oy)

        in_band = valid & (height >= cfg.min_height_m) & (height <= cfg.max_height_m)
        hit_r = np.where(in_band & (range_xy <= cfg.obstacle_max_range_m), range_xy, np.inf)
        hit_row = np.argmin(hit_r, axis=0)
        cols = np.arange(z.shape[1])
        hit_range = hit_r[hit_row, cols]
        has_hit = np.isfinite(hit_range)

        # Free stretch of each ray: the part inside the band. A ray to the floor leaves the band at
        # min_height before its endpoint; only that part says the band is empty. For points inside
        # the band the exit parameter is >= 1, so one formula covers every pixel.
        # A level ray (oz == 0, one image row on a planar pose) stays at the camera's height: inside
        # the band all the way when the camera is, else never.
        bound = np.where(oz > 0, np.float32(cfg.max_height_m), np.float32(cfg.min_height_m)) - np.float32(origin[2])
        level_exit = np.float32(cfg.min_height_m <= origin[2] <= cfg.max_height_m)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t_exit = np.where(oz == 0, level_exit, np.clip(bound / oz, 0.0, 1.0))
        free = np.where(valid, range_xy * np.nan_to_num(t_exit, nan=1.0), np.float32(-1.0))
        free_row = np.argmax(free, axis=0)
        free_r = np.maximum(free[free_row, cols], 0.0)
        length = np.where(has_hit, hit_range, free_r)
        hit = has_hit & (length <= cfg.raytrace_max_range_m)
        length = np.minimum(length, cfg.raytrace_max_range_m)

        keep = length > 0
        # Direction of each ray on the floor plane: that of its endpoint (hit) or farthest free point.
        pick_row = np.where(has_hit, hit_row, free_row)
        dxy = np.stack([ox[pick_row, cols], oy[pick_row, cols]], axis=1).astype(np.float64)
        norm = np.maximum(np.hypot(dxy[:, 0], dxy[:, 1]), 1e-9)
        end = origin[:2] + dxy / norm[:, None] * length[:, None]
        return Scan(origin[:2].copy(), end[keep], hit[keep], float(valid.mean()))
