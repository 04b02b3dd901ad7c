"""Back-projection of glass pixels at the radar range: 3D obstacle points where depth sees through.

The pane is the plane perpendicular to the radar boresight at d_r, unless the valid depth around the
mask (the window or door frame) fits a plane that agrees with d_r; then that plane is used, which gets
the pane's orientation right when the robot does not face it squarely.

Without a usable d_r (no reflector, one beyond ``framed_max_range_m``, or the radar's echo is the
surface depth sees: a pane at the side of the image, out of the beam) each connected part of the
mask may still be placed on the vertical plane of its frame (:func:`glassnav.placement.framed_panes`).
The plane types and fits are in :mod:`glassnav.planes`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from glassnav.config import CameraConfig, GlassPointsConfig
from glassnav.placement import framed_panes
from glassnav.planes import (EMPTY, GlassPoints, Plane, behind_plane, boresight_plane, fit_plane_ransac, pixel_rays,
                             sees_through)


def frame_plane(mask: np.ndarray, depth_m: np.ndarray, camera: CameraConfig, reference: Plane,
                config: GlassPointsConfig, range_m: float, camera_from_radar: np.ndarray,
                up_camera: np.ndarray | None = None) -> Plane | None:
    """Fit the pane's plane to valid depth in a ring around the mask; None if not consistent with d_r.

    With ``up_camera`` (the world's up in the camera frame) the fit is made vertical: panes stand
    upright, and a ring of floor and frame points tilts a free fit by degrees, which moves glass
    tens of centimetres at the mask's top and bottom. The vertical plane keeps the fit's heading and
    goes through its crossing with the boresight."""
    step = config.pixel_stride
    mask_s = np.ascontiguousarray(mask[::step, ::step])
    k = 2 * math.ceil(config.ring_px / step) + 1  # the ring, on the sampled grid
    ring_s = cv2.dilate(mask_s, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))).astype(bool) & ~mask_s.astype(bool)
    d = depth_m[::step, ::step]
    with np.errstate(invalid="ignore"):
        ring_s &= d > 0
    v, u = np.nonzero(ring_s)
    if len(u) < config.min_frame_points:
        return None
    z = d[v, u].astype(np.float64)
    points = pixel_rays(camera, u * step, v * step) * z[:, None]
    fit = fit_plane_ransac(points, config.plane_inlier_m, np.random.default_rng(0))
    if fit is None:
        return None
    normal, offset, inliers = fit
    if inliers.sum() < config.min_frame_points:
        return None
    if normal @ reference.normal < 0:
        normal, offset = -normal, -offset
    if math.degrees(math.acos(min(1.0, float(normal @ reference.normal)))) > config.max_tilt_deg:
        return None
    # d_r must be this plane's: where it crosses the radar boresight, or (a pane turned away from the
    # radar, whose echo comes from the foot of the perpendicular) its distance from the radar.
    origin, axis = camera_from_radar[:3, 3], reference.normal
    denom = float(normal @ axis)
    if denom <= 1e-6:
        return None
    crossing_m = (offset - float(normal @ origin)) / denom
    if _range_error(normal, offset, origin, axis, range_m) > config.plane_consistency_m:
        return None
    if up_camera is not None:
        horizontal = normal - float(normal @ up_camera) * up_camera
        if np.linalg.norm(horizontal) < 1e-6:
            return None
        normal = horizontal / np.linalg.norm(horizontal)
        offset = float(normal @ (origin + crossing_m * axis))
    return Plane(normal, offset, "frame")


def glass_points(mask: np.ndarray, depth_m: np.ndarray, range_m: float | None, camera: CameraConfig,
                 camera_from_radar: np.ndarray, config: GlassPointsConfig,
                 world_from_camera: np.ndarray | None = None,
                 height_band_m: tuple[float, float] | None = None,
                 beam_box_px: tuple[int, int, int, int] | None = None,
                 tracked_planes: tuple[Plane, ...] = ()) -> GlassPoints:
    """Back-project every ``pixel_stride``-th glass pixel of ``mask`` (H, W) onto the pane plane: the
    plane at d_r, or where that fails and ``world_from_camera`` and ``height_band_m`` (world z, metres)
    are given and ``config.framed_panes`` is on, the planes of :func:`framed_panes`.

    At d_r: only the connected parts of the mask that reach into ``beam_box_px`` (the radar's field
    of view in the image, (u0, v0, u1, v1) end-exclusive; None: the whole mask) are placed, the
    others go to :func:`framed_panes`; whether d_r is a pane's range is judged on the mask pixels
    inside the box, where the echo comes from; mask pixels whose depth ends in front of the plane are
    dropped (the camera sees an opaque surface there, nearer than the pane). The pane at d_r is the
    frame's fitted plane, else one of ``tracked_planes`` (camera frame) ahead of the radar, turned at
    most ``max_echo_tilt_deg`` from it, that meets the boresight within ``plane_consistency_m`` of d_r,
    else the plane perpendicular to the boresight."""
    if not mask.any():
        return EMPTY
    rest = None
    if beam_box_px is not None and range_m is not None and config.beam_parts_only:
        mask, rest = _split_by_beam(mask, beam_box_px, config.pixel_stride)
    up = None if world_from_camera is None else np.asarray(world_from_camera, np.float64)[2, :3]
    radar = _radar_points(mask, depth_m, range_m, camera, camera_from_radar, config, beam_box_px, tracked_planes, up)
    framed = config.framed_panes and world_from_camera is not None and height_band_m is not None
    if not framed:
        return radar
    # A reflector beyond framed_max_range_m places no glass within reach of the map.
    if radar is EMPTY or range_m > config.framed_max_range_m:
        rest = mask if rest is None else mask | rest
        radar = EMPTY
    panes = framed_panes(rest, depth_m, camera, config, world_from_camera, height_band_m) if rest is not None else []
    if not panes:
        return radar
    panes = ([radar] if radar is not EMPTY else []) + panes
    return GlassPoints(np.concatenate([p.points_camera for p in panes]), panes[0].plane, tuple(panes))


def _tracked_at_range(planes: tuple[Plane, ...], camera_from_radar: np.ndarray, range_m: float,
                      config: GlassPointsConfig) -> Plane | None:
    """The plane among ``planes`` (normals pointing away from the camera) that meets the radar
    boresight nearest d_r, within ``plane_consistency_m``; None if none does. Only a plane ahead of
    the radar and turned at most ``max_echo_tilt_deg`` from it can have returned the echo: a glass
    side wall or a pane behind the robot at the same distance cannot."""
    origin, axis = camera_from_radar[:3, 3], camera_from_radar[:3, :3] @ np.array([0.0, 0.0, 1.0])
    best, best_err = None, config.plane_consistency_m
    min_facing = math.cos(math.radians(config.max_echo_tilt_deg))
    for plane in planes:
        if float(plane.normal @ axis) < min_facing or plane.offset_m - float(plane.normal @ origin) <= 0:
            continue
        err = _range_error(plane.normal, plane.offset_m, origin, axis, range_m)
        if err <= best_err:
            best, best_err = plane, err
    return best


def _range_error(normal: np.ndarray, offset_m: float, origin: np.ndarray, axis: np.ndarray, range_m: float) -> float:
    """How far d_r is from a plane's range seen from the radar: the nearer of its boresight crossing
    and its perpendicular distance (a specular pane echoes from the foot of the perpendicular, so a
    pane turned by phi crosses the boresight at d_r / cos(phi): 0.19 m past d_r at 3 m and 20 deg)."""
    signed = offset_m - float(normal @ origin)
    denom = float(normal @ axis)
    crossing = abs(signed / denom - range_m) if abs(denom) > 1e-6 else math.inf
    return min(crossing, abs(abs(signed) - range_m))


def _split_by_beam(mask: np.ndarray, beam_box_px: tuple[int, int, int, int],
                   step: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(parts of ``mask`` that reach into the beam's box, the other parts or None when there are
    none), as full-size uint8 masks; connected parts are found on the ``step`` grid."""
    mask_s = np.ascontiguousarray(mask[::step, ::step]).astype(np.uint8)
    count, labels = cv2.connectedComponents(mask_s, connectivity=8)
    u0, v0, u1, v1 = beam_box_px
    seen = np.unique(labels[-(-v0 // step):-(-v1 // step), -(-u0 // step):-(-u1 // step)])
    seen = seen[seen > 0]
    if len(seen) == count - 1:  # every part reaches into the beam
        return mask, None
    inside_s = np.isin(labels, seen)
    inside = np.zeros(mask.shape, np.uint8)
    inside[::step, ::step] = inside_s
    outside = np.zeros(mask.shape, np.uint8)
    outside[::step, ::step] = mask_s.astype(bool) & ~inside_s
    return inside, outside


def _radar_points(mask: np.ndarray, depth_m: np.ndarray, range_m: float | None, camera: CameraConfig,
                  camera_from_radar: np.ndarray, config: GlassPointsConfig,
                  beam_box_px: tuple[int, int, int, int] | None, tracked_planes: tuple[Plane, ...] = (),
                  up_camera: np.ndarray | None = None) -> GlassPoints:
    if range_m is None:
        return EMPTY
    plane = boresight_plane(camera_from_radar, range_m)
    fitted = (frame_plane(mask, depth_m, camera, plane, config, range_m, camera_from_radar, up_camera)
              if config.plane_fit else None)
    plane = fitted or _tracked_at_range(tracked_planes, camera_from_radar, range_m, config) or plane
    step = config.pixel_stride
    v, u = np.nonzero(mask[::step, ::step])
    rays = pixel_rays(camera, u * step, v * step)
    denom = rays @ plane.normal
    ok = denom > 1e-6
    scale = plane.offset_m / denom[ok]  # z of the point (the rays have z = 1)
    keep = (scale > 0) & (scale <= camera.max_depth_m)  # beyond the camera's reach: a ray grazing the plane
    points = rays[ok][keep] * scale[keep, None]
    seen = depth_m[::step, ::step][v, u][ok][keep]
    if beam_box_px is not None:
        u0, v0, u1, v1 = beam_box_px
        uu, vv = u[ok][keep] * step, v[ok][keep] * step
        in_beam = (uu >= u0) & (uu < u1) & (vv >= v0) & (vv < v1)
        if not sees_through(seen[in_beam], points[in_beam, 2], config):
            return EMPTY
    elif not sees_through(seen, points[:, 2], config):
        return EMPTY
    behind = behind_plane(seen, points[:, 2], config)
    if not behind.any():
        return EMPTY
    return GlassPoints(points[behind].astype(np.float32), plane)
