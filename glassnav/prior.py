"""The radar prior: GlassFormer's coarse glass mask from radar/depth disagreement.

Inside the radar's field of view projected into the image, a pixel is labelled glass when the camera
sees nothing there (no depth) or sees farther than the radar's first reflector (depth > d_r + tau):
something reflects 60 GHz at d_r that the camera looks through. A 5x5 opening then closing removes
speckle and fills small holes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from glassnav.config import CameraConfig, PriorConfig
from glassnav.errors import InputError
from glassnav.inputs import is_finite_number


def prior_range(detection, config: PriorConfig, method: str = "robust") -> float | None:
    """d_r for the prior, or None without a reflector that can be glass.

    Glass returns 60 GHz specularly and strongly; weak returns are diffuse clutter (a rough wall at
    a grazing angle, furniture) that glass never produces. So only peaks at least ``min_snr_db``
    above the noise and within ``near_margin_db`` of the strongest are candidates. Among them,
    ``range_select='nearest'`` takes the nearest (a pane stands in front of what it shows);
    ``'strongest'`` and the paper's argmax take the strongest.
    """
    if method == "argmax":
        return detection.peaks[0].range_m if detection.peaks else None
    peaks = [p for p in detection.peaks if p.snr_db >= config.min_snr_db]
    if not peaks:
        return None
    strongest = max(p.amplitude for p in peaks)
    if config.range_select == "strongest":
        return next(p.range_m for p in peaks if p.amplitude == strongest)
    floor = strongest * 10 ** (-config.near_margin_db / 20)
    return min(p.range_m for p in peaks if p.amplitude >= floor)


def radar_roi(camera: CameraConfig, camera_from_radar: np.ndarray, range_m: float,
              beamwidth_deg: float, mode: str = "extrinsic") -> tuple[int, int, int, int] | None:
    """Pixel box (u0, v0, u1, v1), end-exclusive and clipped, of the radar field of view.

    ``extrinsic``: theta * fx wide and theta * fy high, centred where the boresight point at
    ``range_m`` projects through ``camera_from_radar``. ``paper``: the published node's square of
    side theta * fx at the principal point. None when the box misses the image. Raises InputError
    when ``range_m`` is not a finite number.
    """
    if not is_finite_number(range_m):
        raise InputError(f"range_m: expected a finite range in metres, got {range_m!r}")
    theta = math.radians(beamwidth_deg)
    if mode == "paper":
        uc, vc, half_w, half_h = camera.cx, camera.cy, theta * camera.fx / 2, theta * camera.fx / 2
    else:
        boresight = camera_from_radar[:3, :3] @ np.array([0.0, 0.0, range_m]) + camera_from_radar[:3, 3]
        if boresight[2] <= 1e-6:
            return None
        uc = camera.fx * boresight[0] / boresight[2] + camera.cx
        vc = camera.fy * boresight[1] / boresight[2] + camera.cy
        half_w, half_h = theta * camera.fx / 2, theta * camera.fy / 2
    u0, u1 = max(0, round(uc - half_w)), min(camera.width, round(uc + half_w) + 1)
    v0, v1 = max(0, round(vc - half_h)), min(camera.height, round(vc + half_h) + 1)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


def radar_prior(depth_m: np.ndarray, range_m: float | None, camera: CameraConfig,
                camera_from_radar: np.ndarray, config: PriorConfig, beamwidth_deg: float) -> np.ndarray:
    """(H, W) uint8 mask, 1 = glass candidate. ``depth_m``: (H, W) float, 0 or NaN = no depth.

    No radar reflector (``range_m`` None) gives an empty mask: without a return there is no evidence.
    Raises InputError when ``depth_m`` is not (camera.height, camera.width) or ``range_m`` is not None
    or a finite number.
    """
    shape = getattr(depth_m, "shape", None)
    if shape != (camera.height, camera.width):
        got = f"shape {shape}" if shape is not None else type(depth_m).__name__
        raise InputError(f"depth_m: expected an array of shape (camera.height, camera.width) = "
                         f"({camera.height}, {camera.width}), got {got}")
    if range_m is not None and not is_finite_number(range_m):
        raise InputError(f"range_m: expected a finite range in metres or None (no reflector), got {range_m!r}")
    mask = np.zeros(depth_m.shape, dtype=np.uint8)
    if range_m is None:
        return mask
    roi = radar_roi(camera, camera_from_radar, range_m, config.beamwidth_deg or beamwidth_deg, config.mode)
    if roi is None:
        return mask
    u0, v0, u1, v1 = roi
    d = depth_m[v0:v1, u0:u1]
    with np.errstate(invalid="ignore"):
        seen_past = d > range_m + config.tau_m
        see_through = ~(d > 0) | seen_past  # ~(d > 0) also catches NaN
    # a pixel without depth is on no surface: the surface check only matters where depth reads past d_r
    if config.surface_step_rel is not None and seen_past.any():
        see_through &= ~_on_reflector_surface(d, range_m, config.tau_m, config.surface_step_rel)
    mask[v0:v1, u0:u1] = see_through
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (config.kernel_px, config.kernel_px))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)


def _on_reflector_surface(depth_m: np.ndarray, range_m: float, tau_m: float, step_rel: float) -> np.ndarray:
    """(H, W) bool: valid pixels joined (4-neighbours, each step at most ``step_rel`` of the depth)
    to a pixel within ``tau_m`` of ``range_m``."""
    with np.errstate(invalid="ignore"):
        valid = depth_m > 0
        d = np.where(valid, depth_m, 0.0)
        smooth = valid.copy()
        step_x = np.abs(np.diff(d, axis=1)) > step_rel * np.maximum(d[:, 1:], d[:, :-1])
        step_y = np.abs(np.diff(d, axis=0)) > step_rel * np.maximum(d[1:], d[:-1])
    # at a step between two depths the farther pixel leaves its surface, so the two sides stay apart
    step_x &= valid[:, 1:] & valid[:, :-1]
    step_y &= valid[1:] & valid[:-1]
    far_x, far_y = d[:, 1:] > d[:, :-1], d[1:] > d[:-1]
    smooth[:, 1:] &= ~(step_x & far_x)
    smooth[:, :-1] &= ~(step_x & ~far_x)
    smooth[1:] &= ~(step_y & far_y)
    smooth[:-1] &= ~(step_y & ~far_y)
    _, label = cv2.connectedComponents(smooth.astype(np.uint8), connectivity=4)
    at_range = np.unique(label[smooth & (np.abs(d - range_m) <= tau_m)])
    return np.isin(label, at_range[at_range > 0])
