"""Pane planes: the types every glass placement returns, RANSAC plane and line fits, and the test
whether depth sees past a plane (which is what makes a mask part glass rather than a surface).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glassnav.config import CameraConfig, GlassPointsConfig


@dataclass(frozen=True)
class Plane:
    """Points x with normal . x = offset_m, in the camera frame; the normal points away from the camera."""

    normal: np.ndarray  # (3,) unit
    offset_m: float
    source: str  # "boresight" or "frame"


@dataclass(frozen=True)
class GlassPoints:
    points_camera: np.ndarray  # (N, 3) float32, camera frame
    plane: Plane | None  # the (first) pane's plane
    panes: tuple["GlassPoints", ...] = ()  # framed panes: each part's points and plane

    def weights(self, guessed: float) -> np.ndarray:
        """(N,) evidence weight of every point: ``guessed`` on the plane perpendicular to the boresight
        (its orientation is a guess), 1 on fitted, framed or tracked planes."""
        parts = self.panes or (self,)
        return np.concatenate([np.full(len(p.points_camera), guessed if p.plane is not None and
                                       p.plane.source == "boresight" else 1.0, np.float32) for p in parts]
                              + [np.zeros(0, np.float32)])

    def normals_camera(self) -> np.ndarray | None:
        """(N, 3) pane normal of every point (camera frame), or None when there is no plane."""
        if self.panes:
            return np.concatenate([np.broadcast_to(p.plane.normal, (len(p.points_camera), 3)) for p in self.panes])
        return None if self.plane is None else np.broadcast_to(self.plane.normal, (len(self.points_camera), 3))


_SCORE_POINTS = 400  # RANSAC scores its hypotheses on this many points at most

EMPTY = GlassPoints(np.zeros((0, 3), np.float32), None)


def pixel_rays(camera: CameraConfig, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pixel coordinates -> (N, 3) ray directions with z = 1 in the camera frame."""
    return np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, dtype=np.float64)],
                    axis=-1)


def boresight_plane(camera_from_radar: np.ndarray, range_m: float) -> Plane:
    normal = camera_from_radar[:3, :3] @ np.array([0.0, 0.0, 1.0])
    point = camera_from_radar[:3, 3] + range_m * normal
    return Plane(normal, float(normal @ point), "boresight")


def fit_plane_ransac(points: np.ndarray, inlier_m: float, rng: np.random.Generator,
                     iterations: int = 64) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC plane fit of (N, 3) points, all hypotheses scored at once. Returns (normal, offset, inliers)."""
    n = len(points)
    if n < 3:
        return None
    idx = rng.integers(0, n, size=(iterations, 3))
    a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-9
    if not ok.any():
        return None
    normals, a = normals[ok] / norms[ok, None], a[ok]
    return _refine_best(points, normals, np.einsum("ij,ij->i", normals, a), inlier_m)


def _refine_best(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
                 inlier_m: float) -> tuple[np.ndarray, float, np.ndarray] | None:
    """The hypothesis (rows of ``normals``, ``offsets``) with the most inliers, refined by least
    squares on them: (normal, offset, inliers), or None with fewer inliers than the dimension.
    Hypotheses are scored on at most ``_SCORE_POINTS`` evenly spaced points; the inliers are then
    taken from all of them."""
    score = points[:: max(1, -(-len(points) // _SCORE_POINTS))]
    residuals = np.abs(score @ normals.T - offsets)  # (n, K)
    best = int(np.argmax((residuals < inlier_m).sum(axis=0)))
    inliers = np.abs(points @ normals[best] - offsets[best]) < inlier_m
    if inliers.sum() < points.shape[1]:
        return None
    p = points[inliers]
    centroid = p.mean(axis=0)
    normal = np.linalg.svd(p - centroid, full_matrices=False)[2][-1]
    return normal, float(normal @ centroid), inliers


def sees_through(depth_m: np.ndarray, plane_z_m: np.ndarray, config: GlassPointsConfig,
                  empty_passes: bool = True) -> bool:
    """Does depth look past the plane at d_r over the mask? Glass is where it does (or reads nothing).

    When most mask pixels whose depth reaches the plane end on it (within ``see_through_margin_m``)
    rather than past it, the radar's echo comes from the surface depth sees (a wall behind a pane
    whose specular point is out of the beam): d_r is not the pane's range, and placing the mask there
    would put glass on that surface. Pixels whose depth ends clearly before the plane say nothing
    about d_r: they are a nearer object the mask spilled onto (a floor, a frame, a box), and they are
    not placed anyway; counting them let an over-wide mask veto a pane that depth sees through.
    """
    margin = config.see_through_margin_m
    with np.errstate(invalid="ignore"):
        reaches = (depth_m > 0) & (depth_m >= plane_z_m - margin)  # False for 0 / NaN: no depth
    if reaches.sum() < config.min_frame_points:
        return empty_passes
    past = depth_m[reaches] > plane_z_m[reaches] + margin
    return float(past.mean()) >= config.min_see_through_share


def behind_plane(depth_m: np.ndarray, plane_z_m: np.ndarray, config: GlassPointsConfig) -> np.ndarray:
    """(N,) bool: pixels whose depth reads nothing or ends on or past the plane (within
    ``see_through_margin_m``): glass. The others see a nearer object the mask spilled onto."""
    with np.errstate(invalid="ignore"):
        return ~(depth_m > 0) | (depth_m >= plane_z_m - config.see_through_margin_m)


def fit_line_ransac(xy: np.ndarray, inlier_m: float, rng: np.random.Generator,
                    iterations: int = 64) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC line fit of (N, 2) points, all hypotheses scored at once: (unit normal, offset, inliers)
    with normal . p = offset on the line; refined by least squares on the inliers."""
    n = len(xy)
    if n < 2:
        return None
    idx = rng.integers(0, n, size=(iterations, 2))
    d = xy[idx[:, 1]] - xy[idx[:, 0]]
    norms = np.hypot(d[:, 0], d[:, 1])
    ok = norms > 1e-6
    if not ok.any():
        return None
    normals = np.stack([-d[ok, 1], d[ok, 0]], axis=1) / norms[ok, None]
    return _refine_best(xy, normals, np.einsum("ij,ij->i", normals, xy[idx[ok, 0]]), inlier_m)
