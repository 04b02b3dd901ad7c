"""Configuration: plain dataclasses with defaults in code, loadable from JSON or YAML.

One dataclass per pipeline stage, gathered in :class:`GlassnavConfig`. ``to_dict`` gives the
configuration actually used, which replay writes next to every result.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from glassnav.errors import ConfigError

#: Envelope full width at half maximum of one reflector per A121 profile, in 2.5 mm points.
PROFILE_FWHM_POINTS = {1: 16, 2: 30, 3: 54, 4: 76, 5: 132}


def _identity() -> list[list[float]]:
    return np.eye(4).tolist()


def _default_base_from_camera() -> list[list[float]]:
    # Camera 0.30 m above the floor looking along base +x: camera z -> base x, x -> -y, y -> -z.
    return [[0.0, 0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.30],
            [0.0, 0.0, 0.0, 1.0]]


#: Largest image side glassnav accepts anywhere (a small file or a config can ask for gigabytes).
MAX_IMAGE_SIDE = 8192
#: Largest A121 frame, sweeps_per_frame x num_points values.
MAX_RADAR_POINTS = 65535
SPEED_OF_LIGHT_M_S = 299_792_458.0


@dataclass
class CameraConfig:
    """Pinhole intrinsics of the colour image (depth is aligned to it). Defaults: a D455 at 640x480."""

    width: int = 640
    height: int = 480
    fx: float = 390.0
    fy: float = 390.0
    cx: float = 320.0
    cy: float = 240.0
    depth_scale_m: float = 0.001
    min_depth_m: float = 0.4
    max_depth_m: float = 6.0

    def validate(self) -> None:
        _integers(self, "width", "height")
        _finite(self)
        _positive(self, "width", "height", "fx", "fy", "depth_scale_m", "max_depth_m")
        if max(self.width, self.height) > MAX_IMAGE_SIDE:
            raise ConfigError(f"camera.width x camera.height must be at most {MAX_IMAGE_SIDE} x {MAX_IMAGE_SIDE}, "
                              f"got {self.width} x {self.height} pixels")
        if not 0.0 <= self.min_depth_m < self.max_depth_m:
            raise ConfigError(f"camera.min_depth_m must be in [0, max_depth_m), got {self.min_depth_m}")

    def scaled_to(self, width: int, height: int) -> "CameraConfig":
        """Intrinsics for the same camera at another image size (D455 modes share a field of view)."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                                   cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)


@dataclass
class RadarConfig:
    """A121 sweep configuration. Defaults: the GlassFormer paper's Table I."""

    start_point: int = 120
    num_points: int = 200
    step_length: int = 24
    base_step_length_m: float = 0.00250227
    profile: int = 4
    sweeps_per_frame: int = 3
    hwaas: int = 64
    receiver_gain: int = 13
    prf_hz: float = 8.7e6
    beamwidth_deg: float = 40.0

    def validate(self) -> None:
        _integers(self, "start_point", "num_points", "step_length", "profile", "sweeps_per_frame", "hwaas",
                  "receiver_gain")
        _finite(self)
        _positive(self, "num_points", "step_length", "base_step_length_m", "sweeps_per_frame",
                  "beamwidth_deg", "prf_hz")
        if not self.beamwidth_deg < 180.0:
            raise ConfigError(f"radar.beamwidth_deg must be below 180, got {self.beamwidth_deg}")
        if self.num_points * self.sweeps_per_frame > MAX_RADAR_POINTS:
            raise ConfigError(f"radar.num_points x radar.sweeps_per_frame must be at most {MAX_RADAR_POINTS} "
                              f"(an A121 frame), got {self.num_points} x {self.sweeps_per_frame}")
        near, far = self.distances_m()[[0, -1]]
        alias_m = SPEED_OF_LIGHT_M_S / (2.0 * self.prf_hz)
        if not (-alias_m < near and far < alias_m):
            raise ConfigError(f"radar: the sweep from {near:.3f} m to {far:.3f} m must lie within "
                              f"{alias_m:.1f} m, where ranges alias at prf_hz {self.prf_hz:g}")
        if self.profile not in PROFILE_FWHM_POINTS:
            raise ConfigError(f"radar.profile must be 1..5, got {self.profile}")
        if not (1 <= self.hwaas <= 511 and 0 <= self.receiver_gain <= 23):  # the A121's ranges
            raise ConfigError(f"radar.hwaas must be 1..511 and radar.receiver_gain 0..23, got {self.hwaas} "
                              f"and {self.receiver_gain}")

    def distances_m(self) -> np.ndarray:
        """Distance of every point: (start_point + i * step_length) * base_step_length_m."""
        i = np.arange(self.num_points, dtype=np.float64)
        return (self.start_point + i * self.step_length) * self.base_step_length_m

    @property
    def bin_m(self) -> float:
        return self.step_length * self.base_step_length_m

    @property
    def envelope_fwhm_m(self) -> float:
        return PROFILE_FWHM_POINTS[self.profile] * 0.0025


@dataclass
class PeakConfig:
    """Peak extraction. ``method='argmax'`` is the paper's; ``'robust'`` (default) thresholds first."""

    method: str = "robust"
    min_range_m: float = 0.76  # PROFILE_4 direct leakage reaches the noise floor here
    max_range_m: float | None = None
    threshold: str = "cfar"  # "cfar" or "noise"
    noise_factor: float = 5.0  # threshold in noise sigmas (Rayleigh floor)
    cfar_factor: float = 3.0  # threshold as a multiple of the CFAR window mean
    cfar_guard_m: float = 0.38  # about two PROFILE_4 envelope widths
    cfar_window_m: float = 0.60
    max_peaks: int = 8

    def validate(self) -> None:
        if self.method not in ("robust", "argmax"):
            raise ConfigError(f"peaks.method must be 'robust' or 'argmax', got {self.method!r}")
        if self.threshold not in ("cfar", "noise"):
            raise ConfigError(f"peaks.threshold must be 'cfar' or 'noise', got {self.threshold!r}")
        _finite(self, "peaks")
        _integers(self, "max_peaks", section="peaks")
        _positive(self, "noise_factor", "cfar_factor", "cfar_window_m", "max_peaks", section="peaks")
        if not self.cfar_guard_m >= 0:  # a negative guard puts the tested bin in its own background window
            raise ConfigError(f"peaks.cfar_guard_m must be >= 0, got {self.cfar_guard_m!r}")
        if self.max_range_m is not None and not self.max_range_m > self.min_range_m:
            raise ConfigError(f"peaks.max_range_m must be None or greater than peaks.min_range_m "
                              f"({self.min_range_m!r}), got {self.max_range_m!r}")


@dataclass
class PriorConfig:
    """Radar prior mask (GlassFormer's M). ``mode='paper'`` reproduces the published node."""

    mode: str = "extrinsic"  # "extrinsic" or "paper"
    range_select: str = "nearest"  # d_r: "nearest" strong reflector (glass is in front) or "strongest"
    min_snr_db: float = 20.0  # weaker returns are clutter, not glass
    near_margin_db: float = 12.0  # "nearest" considers peaks within this of the strongest
    # A pixel is a glass candidate where depth reads more than tau_m past d_r. 0.8 m keeps the prior off
    # oblique walls and the beam's far side (precision 0.72 against 0.54 at 0.1 m on sim_v3's val split,
    # recall 0.26 against 0.28: examples/prior_quality.py) and is what the shipped weights were trained on.
    tau_m: float = 0.80
    # Drop see-through pixels on the surface the camera sees at d_r (joined to it by depth steps of at most
    # this share: an oblique or side wall seen farther along). None keeps them all, as the paper does. At
    # 0.1 the frames whose prior lies all off the glass fall from 31 of 160 to 6 of 135 on sim_v3's val
    # split, precision 0.72 -> 0.90, recall 0.26 -> 0.24 (examples/prior_quality.py --surface-step); the
    # shipped GlassFormer was trained on these priors.
    surface_step_rel: float | None = 0.1
    kernel_px: int = 5
    beamwidth_deg: float | None = None  # None: radar.beamwidth_deg

    def validate(self) -> None:
        if self.mode not in ("extrinsic", "paper"):
            raise ConfigError(f"prior.mode must be 'extrinsic' or 'paper', got {self.mode!r}")
        if self.range_select not in ("nearest", "strongest"):
            raise ConfigError(f"prior.range_select must be 'nearest' or 'strongest', got {self.range_select!r}")
        _finite(self, "prior")
        if not self.tau_m >= 0:
            raise ConfigError(f"prior.tau_m must be >= 0, got {self.tau_m!r}")
        # OpenCV's opening and closing with an even rectangle shift the mask (by 2 px at 2, 4 and 6)
        k = self.kernel_px
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1 or k % 2 == 0:
            raise ConfigError(f"prior.kernel_px must be an odd integer >= 1, got {k!r}")
        if self.beamwidth_deg is not None and not 0.0 < self.beamwidth_deg < 180.0:
            raise ConfigError(f"prior.beamwidth_deg must be None (radar.beamwidth_deg) or in (0, 180), "
                              f"got {self.beamwidth_deg!r}")
        if self.surface_step_rel is not None and not 0 < self.surface_step_rel < 1:
            raise ConfigError(f"prior.surface_step_rel must be None or in (0, 1), got {self.surface_step_rel!r}")


#: The segmenter's probability threshold in the nav loop. A glass pixel missed costs more there than a
#: false one (the camera then clears the cell; a false pixel still needs the radar's range and depth that
#: sees past it), so it maximises F2 (recall weighted 4:1) on the validation split rather than IoU:
#: `glassnav evaluate /work/data/sim_v3_tau08_ss10 --split val --subsets mixed --thresholds 0.2,0.25,0.3,0.35,0.4,0.5`
#: with the shipped weights gave F2 0.913, 0.913, 0.910, 0.906, 0.901, 0.888 (2026-12-14, docs/model.md);
#: 0.25 is the best by 0.0003, with the higher precision.
MASK_THRESHOLD = 0.25


@dataclass
class ModelConfig:
    """The glass segmentation model. ``path``: a weights file; ``'default'``: the shipped
    models/glassformer_b0_fast (the radar prior alone, with a warning, where it is not installed);
    ``'none'``: the radar prior is the glass mask.

    The shipped model is the default: over every built-in scene and lighting it holds more of the
    glass than the radar prior alone (docs/benchmarks.md, "Map quality").
    """

    path: str = "default"
    backend: str = "torch"  # "torch" or "onnx" (needs `glassnav export-onnx MODEL` once)
    threads: int = 2
    threshold: float = MASK_THRESHOLD  # on the glass probability

    def validate(self) -> None:
        if self.backend not in ("torch", "onnx"):
            raise ConfigError(f"model.backend must be 'torch' or 'onnx', got {self.backend!r}")
        if not 0.0 < self.threshold < 1.0 or self.threads < 1:
            raise ConfigError("model.threshold must be in (0, 1) and model.threads >= 1")


@dataclass
class GlassPointsConfig:
    """Back-projection of glass pixels at the radar range."""

    pixel_stride: int = 4  # back-project every n-th glass pixel in each direction
    plane_fit: bool = True  # fit the pane to valid depth around the mask (its frame) when consistent
    ring_px: int = 15  # width of the band around the mask searched for frame depth
    min_frame_points: int = 40
    plane_inlier_m: float = 0.03
    plane_consistency_m: float = 0.15  # fitted plane must meet the boresight within this of d_r
    max_tilt_deg: float = 45.0  # fitted normal within this of the boresight
    # A tracked pane turned further than this from the radar cannot have returned d_r: its foot of the
    # perpendicular, where a specular echo comes from, lies where a 40-degree beam's amplitude pattern
    # is below 1 % (73 degrees), under the noise at any indoor range.
    max_echo_tilt_deg: float = 70.0
    # A frame's mask is placed at d_r only if at least this share of its pixels whose depth reaches
    # the plane see more than see_through_margin_m past it (else d_r is the surface depth sees, not
    # glass); pixels ending before the plane are a nearer surface the mask spilled onto, not a vote.
    see_through_margin_m: float = 0.10
    min_see_through_share: float = 0.5
    # Without a usable d_r, place each part of the mask on the vertical plane of its frame
    # (placement.framed_panes), out to framed_max_range_m; the frame's depth counts from
    # frame_min_height_m (world z: above the floor) to the grid's max_height_m.
    # d_r places only the connected parts of the mask that reach into the radar's field of view.
    beam_parts_only: bool = True
    framed_panes: bool = True
    framed_max_range_m: float = 4.5
    frame_min_height_m: float = 0.15

    def validate(self) -> None:
        _positive(self, "pixel_stride", "min_frame_points", "plane_inlier_m", "plane_consistency_m",
                  "see_through_margin_m", "framed_max_range_m")
        if self.ring_px < 0:
            raise ConfigError(f"glass_points.ring_px must be >= 0, got {self.ring_px}")
        if not 0.0 <= self.min_see_through_share <= 1.0:
            raise ConfigError(f"glass_points.min_see_through_share must be in [0, 1], got {self.min_see_through_share}")
        for name in ("max_tilt_deg", "max_echo_tilt_deg"):
            if not 0.0 <= getattr(self, name) < 90.0:
                raise ConfigError(f"glass_points.{name} must be in [0, 90), got {getattr(self, name)!r}")


@dataclass
class GridConfig:
    """2D log-odds occupancy grid. Update values: OctoMap's defaults."""

    resolution_m: float = 0.05
    tile_cells: int = 64
    hit: float = 0.85
    miss: float = -0.41
    clamp_min: float = -2.0
    clamp_max: float = 3.5
    occupied_thresh: float = 0.65  # probability; nav2 map_saver's
    free_thresh: float = 0.196
    min_height_m: float = 0.05  # obstacle height band, world z
    max_height_m: float = 1.80
    raytrace_max_range_m: float = 5.0
    obstacle_max_range_m: float = 4.5
    # A frame that would stretch the dense map past this many cells is refused (a pose glitch far away
    # would otherwise need gigabytes at the next snapshot); 1e8 cells is 500 m x 500 m at 0.05 m.
    max_map_cells: int = 100_000_000
    depth_stride: int = 2  # image rows/columns sampled when collapsing depth to a scan
    glass_hit: float = 0.85
    glass_clamp_max: float = 3.5
    glass_threshold: float = 0.5  # glass log-odds above which a cell is held as glass
    glass_release: float = 0.6  # removed per frame of radar evidence that the pane is gone
    # Share of glass_hit that a point on the plane perpendicular to the boresight gives its cell (that
    # plane's orientation is a guess); below glass_threshold / glass_hit, two frames must agree.
    guessed_glass_weight: float = 0.5
    release_cone_deg: float = 15.0  # the pane's normal must be this close to the boresight
    release_lateral_m: float = 0.25  # and the cell this close to the radar's specular point on it
    release_margin_m: float = 0.25  # a reflector must be this much farther (or absent) to release

    def validate(self) -> None:
        _positive(self, "resolution_m", "tile_cells", "hit", "clamp_max", "raytrace_max_range_m",
                  "obstacle_max_range_m", "depth_stride", "glass_hit", "glass_threshold", "glass_release",
                  "max_map_cells")
        if not (self.miss < 0 and self.clamp_min < 0):
            raise ConfigError("grid.miss and grid.clamp_min must be negative")
        if not 0.0 < self.free_thresh < 0.5 < self.occupied_thresh < 1.0:
            raise ConfigError("grid thresholds must satisfy 0 < free_thresh < 0.5 < occupied_thresh < 1")
        # A clamp inside a threshold would keep every cell from ever reaching it: no free or no occupied cells.
        if not self.clamp_min < self.free_logodds:
            raise ConfigError(f"grid.clamp_min ({self.clamp_min}) must be below free_thresh's log-odds "
                              f"({self.free_logodds:.3f}), or no cell is ever free")
        if not self.clamp_max > self.occupied_logodds:
            raise ConfigError(f"grid.clamp_max ({self.clamp_max}) must be above occupied_thresh's log-odds "
                              f"({self.occupied_logodds:.3f}), or no cell is ever occupied")
        if not self.glass_clamp_max > self.glass_threshold:
            raise ConfigError(f"grid.glass_clamp_max ({self.glass_clamp_max}) must be above grid.glass_threshold "
                              f"({self.glass_threshold}), or no glass is ever held")
        if self.min_height_m >= self.max_height_m:
            raise ConfigError("grid.min_height_m must be below grid.max_height_m")
        if not 0.0 < self.guessed_glass_weight <= 1.0:
            raise ConfigError(f"grid.guessed_glass_weight must be in (0, 1], got {self.guessed_glass_weight}")

    @property
    def occupied_logodds(self) -> float:
        return _logit(self.occupied_thresh)

    @property
    def free_logodds(self) -> float:
        return _logit(self.free_thresh)


@dataclass
class TrackerConfig:
    # measure_planes
    ransac_threshold_m: float = 0.06  # max distance of an inlier from the plane
    ransac_iterations: int = 200
    max_planes: int = 4  # panes extracted per frame
    min_inliers: int = 30  # glass inliers for a pane measurement
    max_tilt_deg: float = 20.0  # RANSAC planes further from vertical are not panes
    min_sigma_m: float = 0.005  # floor on the residual sigma, so a tiny clean fit is not overconfident
    # Residuals cut at the RANSAC threshold (about 2 sigma) understate the variance by about 1 / 0.77.
    covariance_scale: float = 1.3
    # Floor on the sd of the pane's offset per frame: glass depth carries biases (back-projection at the
    # radar range, pose error) that averaging many points does not remove; this lets the radar lead.
    min_offset_sigma_m: float = 0.01
    seed: int | None = 0  # open3d RANSAC seed (None: not seeded)
    # filter
    # Per frame. Panes do not move; a little noise keeps the filter from freezing on a slow drift
    # (pose error). A door that swings is released by the radar or deleted by misses instead.
    process_sigma_theta_rad: float = math.radians(0.02)
    process_sigma_d_m: float = 0.0005
    gate_chi2: float = 13.82  # chi-square, 2 dof, 99.9 %: a 99 % gate drops one pane-frame in fifty
    max_extent_gap_m: float = 0.5  # a measurement this far past a track's ends along the line is another pane
    # Glass pixels that this frame's radar range did not place go on the confirmed pane their ray
    # crosses (up to max_extent_gap_m past its ends), where depth sees past it: the pane grows where
    # the segmenter sees glass the radar never faced (an end of a long pane seen at a grazing angle).
    extend_with_mask: bool = True
    # lifecycle
    confirm_hits: int = 3  # N
    delete_misses: int = 10  # M, consecutive frames in view and unseen
    tentative_misses: int = 2  # a tentative track unseen this often in view is dropped
    tentative_max_age_frames: int = 30  # a tentative track without a hit for this many frames is dropped
    visible_fraction: float = 0.5  # of the pane's length inside the view for a miss to count
    # radar
    radar_update: bool = True  # range updates from the radar (off: camera planes only)
    radar_beamwidth_deg: float = 40.0
    radar_sigma_m: float = 0.005
    # A metric gate, not chi-square: the radar is the better range sensor, and a camera bias of a few
    # cm would otherwise gate out the very returns that correct it. Well inside release_margin_m.
    radar_gate_m: float = 0.05
    radar_edge_margin_m: float = 0.05  # the foot must lie this far inside the pane's extent
    release_margin_m: float = 0.10  # a reflector within this of the pane's range counts as the pane
    release_frames: int = 3  # K frames of the radar seeing past a pane release it (door opened)

    def validate(self) -> None:
        _positive(self, "ransac_threshold_m", "ransac_iterations", "max_planes", "min_inliers", "min_sigma_m",
                  "covariance_scale", "min_offset_sigma_m", "gate_chi2", "confirm_hits", "delete_misses",
                  "tentative_misses", "tentative_max_age_frames", "radar_beamwidth_deg", "radar_sigma_m",
                  "radar_gate_m", "release_frames")
        for name in ("process_sigma_theta_rad", "process_sigma_d_m", "max_extent_gap_m", "radar_edge_margin_m",
                     "release_margin_m"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"tracker.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.max_tilt_deg < 90.0:
            raise ConfigError(f"tracker.max_tilt_deg must be in [0, 90), got {self.max_tilt_deg}")
        if not 0.0 < self.visible_fraction <= 1.0:
            raise ConfigError(f"tracker.visible_fraction must be in (0, 1], got {self.visible_fraction}")


@dataclass
class VoxelConfig:
    """3D voxel map. Update values: OctoMap's defaults."""

    resolution_m: float = 0.10
    block_voxels: int = 16  # voxels per side of a hashed block
    hit: float = 0.85
    miss: float = -0.41
    clamp_min: float = -2.0
    clamp_max: float = 3.5
    occupied_thresh: float = 0.65  # probability
    glass_hit: float = 0.85
    glass_clamp_max: float = 3.5
    glass_threshold: float = 0.5  # glass log-odds above which a voxel is held as glass
    glass_release: float = 0.6  # removed per call of ``release``
    max_range_m: float = 5.0  # rays are truncated here; points past it mark nothing
    max_rays: int = 50_000  # rays cast per frame after endpoint-voxel deduplication
    # GlassCostmap inserts every Nth depth pixel in rows and columns; 0: the largest N whose pixel
    # spacing at max_range_m is still one voxel (fx * resolution_m / max_range_m), so no voxel facing
    # the camera within range goes without a point.
    pixel_stride: int = 0

    @property
    def occupied_logodds(self) -> float:
        p = self.occupied_thresh
        return math.log(p / (1.0 - p))

    def stride_for(self, fx: float) -> int:
        """The depth pixel stride used with a camera of focal length ``fx`` (pixels)."""
        return self.pixel_stride or max(1, int(fx * self.resolution_m / self.max_range_m))

    def validate(self) -> None:
        for name in ("resolution_m", "block_voxels", "hit", "clamp_max", "glass_hit", "glass_clamp_max",
                     "glass_release", "max_range_m", "max_rays"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"voxel.{name} must be positive, got {getattr(self, name)!r}")
        if not (self.miss < 0 and self.clamp_min < 0):
            raise ConfigError("voxel.miss and voxel.clamp_min must be negative")
        if not (isinstance(self.pixel_stride, int) and self.pixel_stride >= 0):
            raise ConfigError(f"voxel.pixel_stride must be an integer >= 0 (0: automatic), got {self.pixel_stride!r}")
        if not 0.5 < self.occupied_thresh < 1.0:
            raise ConfigError(f"voxel.occupied_thresh must be in (0.5, 1), got {self.occupied_thresh}")
        side = 2 * math.ceil(self.max_range_m / self.resolution_m) + 2 + 2 * self.block_voxels
        if side ** 3 > 2 ** 27:  # the per-frame scratch window would pass ~128 M voxels
            raise ConfigError(f"voxel.max_range_m / resolution_m too large: {side}^3 voxel window per frame")


@dataclass
class CostmapConfig:
    """nav2-style inflation (costmap_2d InflationLayer semantics)."""

    inscribed_radius_m: float = 0.22
    inflation_radius_m: float = 0.55
    cost_scaling_factor: float = 10.0
    inflate_unknown: bool = False

    def validate(self) -> None:
        if not 0 <= self.inscribed_radius_m <= self.inflation_radius_m:
            raise ConfigError("costmap needs 0 <= inscribed_radius_m <= inflation_radius_m")
        _positive(self, "cost_scaling_factor")


MAPS = ("2d", "3d", "both")


@dataclass
class GlassnavConfig:
    """Everything :class:`glassnav.GlassCostmap` needs. ``glass=False`` gives the depth-only baseline."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    radar: RadarConfig = field(default_factory=RadarConfig)
    peaks: PeakConfig = field(default_factory=PeakConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    glass_points: GlassPointsConfig = field(default_factory=GlassPointsConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    # Track panes over time, draw confirmed ones into the glass layer and place glass pixels the radar
    # did not on them: over the built-in scenes it holds more glass (docs/benchmarks.md, "Map quality").
    tracking: bool = True
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    # Which maps to keep: "2d" the occupancy grid (costmap, nav2 exports), "3d" the voxel map, "both".
    maps: str = "2d"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    base_from_camera: list = field(default_factory=_default_base_from_camera)
    camera_from_radar: list = field(default_factory=_identity)
    glass: bool = True

    def validate(self) -> "GlassnavConfig":
        if self.maps not in MAPS:
            raise ConfigError(f"maps must be one of {', '.join(MAPS)}, got {self.maps!r}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):  # the config is written beside every result, as JSON
                _finite(value, f.name)
            if hasattr(value, "validate"):
                value.validate()
        from glassnav.geometry import check_rigid

        for name in ("base_from_camera", "camera_from_radar"):
            check_rigid(np.asarray(getattr(self, name), dtype=np.float64), name, error=ConfigError)
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "GlassnavConfig":
        return _from_dict(cls, data, "config").validate()

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "GlassnavConfig":
        """Read a JSON or YAML file holding any subset of the fields."""
        return cls.from_dict(read_mapping_file(path))


def read_mapping_file(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON or YAML file holding one mapping; ConfigError naming the file otherwise."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read configuration ({exc.strerror})") from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = json.loads(text)
    except Exception as exc:  # yaml and json raise different types
        raise ConfigError(f"{path}: not valid {path.suffix[1:] or 'JSON'}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of configuration fields")
    return data


def _cli_number(convert, test, expected: str):
    """An argparse ``type``: ``convert`` the text, refuse it unless ``test`` holds."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not test(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value
    parse.__name__ = expected  # argparse names the type in its messages
    return parse


#: Command-line argument types (argparse ``type=``): bad values end in argparse's usage error, exit 2.
positive_int = _cli_number(int, lambda v: v > 0, "a positive integer")
non_negative_int = _cli_number(int, lambda v: v >= 0, "an integer >= 0")
positive_float = _cli_number(float, lambda v: math.isfinite(v) and v > 0, "a finite positive number")
finite_float = _cli_number(float, math.isfinite, "a finite number")


def parse_size(text: str, name: str = "--size") -> tuple[int, int]:
    """"WxH" -> (W, H) in pixels."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"{name}: expected WxH, e.g. 256x192, got {text!r}") from None
    if w < 1 or h < 1:
        raise ConfigError(f"{name}: expected positive sizes, got {text!r}")
    return w, h


def _from_dict(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}")
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return _from_dict(hint, value, where)
    args = typing.get_args(hint)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if hint is list:
        arr = np.asarray(value, dtype=object)
        if arr.shape != (4, 4):
            raise ConfigError(f"{where}: expected a 4x4 matrix, got shape {arr.shape}")
        try:
            return np.asarray(value, dtype=np.float64).tolist()
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected numbers in the 4x4 matrix") from None
    return value


def _integers(obj: Any, *names: str, section: str | None = None) -> None:
    section = section or type(obj).__name__.removesuffix("Config").lower()
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(f"{section}.{name} must be an integer, got {value!r}")


def _finite(obj: Any, section: str | None = None) -> None:
    """Every float field of the section (named ``section``, else after its class) is a finite number."""
    section = section or type(obj).__name__.removesuffix("Config").lower()
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{section}.{f.name} must be a finite number, got {v!r}")


def _positive(obj: Any, *names: str, section: str | None = None) -> None:
    section = section or type(obj).__name__.removesuffix("Config").lower()
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"{section}.{name} must be positive, got {value!r}")


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))
