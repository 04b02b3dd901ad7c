"""``GlassCostmap``: the core object. One RGB-D + radar frame in, a glass-aware occupancy grid out.

No I/O happens here; readers, replay, exports to disk and visualizers sit outside and call it. Per
frame, data flows one way: radar profile -> peak d_r -> radar prior -> glass mask -> glass points ->
grid. Everything is validated before the grid is touched, so a rejected frame leaves it unchanged.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from glassnav import radar as radar_stage
from glassnav.config import GlassnavConfig
from glassnav.costmap import costmap_from_grid
from glassnav.errors import ConfigError, InputError, ModelError
from glassnav.geometry import as_world_from_base, depth_points_world, segment_points, transform_points
from glassnav.glass_points import glass_points
from glassnav.grid import OccupancyGrid, RadarBeam
from glassnav.gridmap import GridMap
from glassnav.inputs import check_rgb, check_stamp, depth_to_metres
from glassnav.placement import points_on_tracked_panes
from glassnav.planes import Plane
from glassnav.prior import prior_range, radar_prior, radar_roi
from glassnav.scan import ScanExtractor
from glassnav.viz import NullVisualizer
from glassnav.voxel_map import VoxelMap

log = logging.getLogger("glassnav")


class Segmenter(Protocol):
    """Anything that turns an RGB image and the radar prior into a glass mask."""

    def __call__(self, rgb: np.ndarray, radar_prior: np.ndarray) -> np.ndarray:
        """rgb uint8 (H, W, 3), radar_prior bool (H, W) -> bool (H, W) glass mask."""


@dataclass(frozen=True)
class FrameResult:
    glass_mask: np.ndarray  # (H, W) bool, what was back-projected
    radar_prior: np.ndarray  # (H, W) bool
    detection: "radar_stage.RadarDetection"
    range_m: float | None  # d_r used for the prior and the glass points
    glass_points_world: np.ndarray  # (N, 3) float32, this frame's (tracked panes are drawn besides)
    plane_camera: Plane | None
    world_from_base: np.ndarray  # (4, 4)
    depth_valid_fraction: float
    depth_nonfinite: int  # NaN/inf depth pixels read as no depth
    timings_ms: dict[str, float]
    tracks: tuple = ()  # confirmed glassnav.tracker.Track within reach of this frame, after it
    depth_m: np.ndarray | None = None  # (H, W) float32 metres as integrated, 0 = no depth

    @property
    def status(self) -> str:
        """"ok", or "no_depth" when no pixel had usable depth (normal facing glass up close)."""
        return "ok" if self.depth_valid_fraction > 0 else "no_depth"


class GlassCostmap:
    """Glass-aware costmap for a nav loop: call :meth:`update` once per synchronised frame.

    Threads: one thread calls ``update``; any number may read meanwhile through ``grid_map``,
    ``occupancy``, ``costmap``, ``export`` and ``save_state``, which see the state after a whole
    frame, never part of one (a lock held while a frame is applied, a few milliseconds).
    """

    def __init__(self, config: GlassnavConfig | None = None, segmenter: Segmenter | Callable | None = None,
                 radar_background: np.ndarray | None = None, visualizer=None):
        """visualizer: None, or a glassnav.viz visualizer that gets every frame (it throttles itself);
        with one attached, a depth-only grid of the same frames is kept beside the map to show."""
        if config is not None and not isinstance(config, GlassnavConfig):
            raise ConfigError(f"config: expected a GlassnavConfig (GlassnavConfig.from_dict reads a mapping), got "
                              f"{type(config).__name__}")
        self.config = (config or GlassnavConfig()).validate()
        self.segmenter_source = "given" if segmenter is not None else "radar prior"
        self.segmenter = segmenter if segmenter is not None else self._default_segmenter()
        maps = self.config.maps
        self.grid = OccupancyGrid(self.config.grid, glass=self.config.glass) if maps in ("2d", "both") else None
        self.voxels = VoxelMap(self.config.voxel) if maps in ("3d", "both") else None
        self.visualizer = visualizer if visualizer is not None else NullVisualizer()
        self.depth_only = None
        if self.visualizer.enabled and self.grid is not None and self.config.glass:
            self.depth_only = OccupancyGrid(self.config.grid, glass=False)
        self._base_from_camera = np.asarray(self.config.base_from_camera, dtype=np.float64)
        self._camera_from_radar = np.asarray(self.config.camera_from_radar, dtype=np.float64)
        self._scan = ScanExtractor(self.config.camera, self.config.grid)
        self._background = None
        if radar_background is not None:
            self._background = radar_stage.make_profile(radar_background, self.config.radar,
                                                        name="radar_background").amplitude
        self.tracker = None
        if self.config.tracking and self.config.glass:
            from glassnav.tracker import GlassPlaneTracker

            self.tracker = GlassPlaneTracker(self.config.tracker)
        self._world_from_base = np.eye(4)
        self._last_stamp_ns: int | None = None
        self._told_no_model = False
        self._lock = threading.RLock()
        self.frames = 0

    @classmethod
    def from_session(cls, session, config: GlassnavConfig | None = None, **kwargs) -> "GlassCostmap":
        """A costmap with a recorded session's camera, radar and extrinsics (a path or a Session)."""
        from glassnav.session import Session

        if not isinstance(session, Session):
            session = Session.open(session)
        return cls(session.apply_to(config or GlassnavConfig()), **kwargs)

    # ---- the one verb ----------------------------------------------------------------------------
    def update(self, rgb: np.ndarray, depth: np.ndarray, radar: object, pose: object = None,
               stamp_ns: int | None = None, index: int | None = None) -> FrameResult:
        """Integrate one frame.

        rgb: uint8 (H, W, 3). depth: uint16 in ``camera.depth_scale_m`` units or float metres, aligned
        to rgb, along camera z. radar: amplitude (num_points,), complex IQ (sweeps, num_points) or a
        RangeProfile. pose: world_from_base as 4x4 or (x, y, yaw); None keeps the last pose (the
        identity before the first). stamp_ns: the frame's time in integer ns (the visualizer's time line);
        when given it must be after the last stamped frame's, so a repeated or out-of-order frame is refused.
        index: the frame's number in its recording, for the visualizer's frame time line (default: the
        count of frames integrated, which differs once a frame was skipped).
        Raises InputError (the maps unchanged) when an argument is malformed.

        numpy's BLAS runs on one thread meanwhile: the matrices here are small, and an idle BLAS
        thread pool spins on the cores the network needs (on 2 cores it tripled the segmenter's time).
        """
        with _blas_one_thread():
            return self._update(rgb, depth, radar, pose, stamp_ns, index)

    def _update(self, rgb, depth, radar, pose, stamp_ns, index) -> FrameResult:
        cfg = self.config
        clock = _Clock()
        rgb = check_rgb(rgb, cfg.camera)
        depth_m, nonfinite = depth_to_metres(depth, cfg.camera)
        profile = radar_stage.make_profile(radar, cfg.radar, background=self._background, name="radar")
        world_from_base = self._world_from_base if pose is None else as_world_from_base(pose)
        if stamp_ns is not None:
            stamp_ns = check_stamp(stamp_ns, self._last_stamp_ns)
        clock.lap("validate")

        detection = radar_stage.find_peaks(profile, cfg.peaks, cfg.radar)
        range_m = prior_range(detection, cfg.prior, cfg.peaks.method)
        clock.lap("radar")

        prior = radar_prior(depth_m, range_m, cfg.camera, self._camera_from_radar, cfg.prior,
                            cfg.radar.beamwidth_deg).astype(bool)
        clock.lap("prior")
        mask = self._segment(rgb, prior) if cfg.glass else np.zeros_like(prior)
        clock.lap("segment")

        world_from_camera = world_from_base @ self._base_from_camera
        # Confirmed panes within reach, as they stood before this frame (placement uses them twice).
        nearby = self._confirmed_near(world_from_camera) if self.tracker is not None else []
        glass = glass_points(mask.astype(np.uint8), depth_m, range_m, cfg.camera, self._camera_from_radar,
                             cfg.glass_points, world_from_camera,
                             (cfg.glass_points.frame_min_height_m, cfg.grid.max_height_m),
                             self._beam_box(range_m), _camera_planes(nearby, world_from_camera))
        points_world = transform_points(world_from_camera, glass.points_camera.astype(np.float64))
        clock.lap("glass_points")

        beam = self._beam(world_from_camera, detection)
        normal_xy = None
        if glass.panes:  # framed panes: each part its own (vertical) normal
            normal_xy = (glass.normals_camera() @ world_from_camera[:3, :3].T)[:, :2]
        elif glass.plane is not None:
            normal_xy = (world_from_camera[:3, :3] @ glass.plane.normal)[:2]
            normal_xy = normal_xy if np.hypot(*normal_xy) > 0.5 else None  # a pane far from vertical
        scan = self._scan.extract(depth_m, world_from_camera)
        self._check_extent(scan, points_world, world_from_base)
        clock.lap("scan")
        # Everything that changes the costmap's state happens under the lock, so that a planner thread
        # reading a snapshot (grid_map, occupancy, costmap, export) sees whole frames only.
        with self._lock:
            if stamp_ns is not None:  # again under the lock: another thread may have integrated a frame since
                check_stamp(stamp_ns, self._last_stamp_ns)
            weight = glass.weights(cfg.grid.guessed_glass_weight)
            if self.tracker is not None and cfg.tracker.extend_with_mask:
                points_world, normal_xy, weight = self._extend_tracked(
                    nearby, mask, depth_m, world_from_camera, glass, points_world, normal_xy, weight)
            tracks, forget, grid_points, voxel_glass, voxel_forget = (), None, points_world, points_world, None
            voxel_weight = weight  # a guessed plane's points count for less in 3D too
            if self.tracker is not None:
                tracks, track_points, track_normals, forget = self._track(points_world, world_from_camera, beam)
                if len(track_points):
                    own = np.broadcast_to(normal_xy if normal_xy is not None else np.nan, (len(points_world), 2))
                    grid_points = np.concatenate([points_world, track_points])
                    normal_xy = _fill_normals(np.concatenate([own, track_normals]), grid_points, world_from_camera)
                    weight = np.concatenate([weight, np.ones(len(track_points), np.float32)])
                if self.voxels is not None:
                    step = self.config.voxel.resolution_m / 2
                    voxel_glass = np.concatenate([points_world, *(_quad_points(t, step) for t in tracks)])
                    voxel_weight = np.concatenate([voxel_weight, np.ones(len(voxel_glass) - len(points_world),
                                                                         np.float32)])
                    lateral = self.config.grid.release_lateral_m
                    voxel_forget = [_quad_points(t, step, t.released_span_s(lateral))
                                    for t in self.tracker.removed if t.status == "released"]
            clock.lap("tracking")

            if self.grid is not None:
                self.grid.integrate(scan, grid_points, beam, normal_xy, forget, weight)
            clock.lap("grid")
            if self.voxels is not None:
                for released in voxel_forget or ():
                    self.voxels.release(released, self.config.voxel.glass_clamp_max)
                self.voxels.integrate(self._depth_points(depth_m, world_from_camera), world_from_camera[:3, 3],
                                      voxel_glass, voxel_weight)
                clock.lap("voxels")
            if self.depth_only is not None:
                self.depth_only.integrate(scan, np.zeros((0, 3)), None)
            self._world_from_base = world_from_base
            self._last_stamp_ns = stamp_ns if stamp_ns is not None else self._last_stamp_ns
            self.frames += 1
        result = FrameResult(mask, prior, detection, range_m, points_world.astype(np.float32), glass.plane,
                             world_from_base.copy(), scan.valid_fraction, nonfinite, clock.laps, tuple(tracks), depth_m)
        if self.visualizer.enabled:
            self._visualize(rgb, depth_m, result, stamp_ns, self.frames - 1 if index is None else int(index))
        return result

    # ---- stages that need the object's state -----------------------------------------------------
    def _default_segmenter(self):
        """The model ``config.model.path`` names, or None for the radar prior alone."""
        from glassnav.segmenter import Segmenter, SegmenterConfig, resolve_model_path

        if not self.config.glass:
            return None
        m = self.config.model
        path = resolve_model_path(m.path)
        if path is None:
            if m.path == "default":
                log.warning("the shipped segmentation model is not installed: the radar prior is the glass mask")
            return None
        from glassnav.segmenter import weights_digest

        self.segmenter_source = f"{path.resolve()} (sha256 {weights_digest(path)})"  # which weights made the map
        segmenter = Segmenter.from_file(path, SegmenterConfig(m.backend, m.threads, m.threshold))
        trained = segmenter.card.get("training", {}).get("data", {}).get("prior")
        if segmenter.uses_radar and trained is not None:
            for key in ("tau_m", "surface_step_rel"):  # the prior's fields that change what the model sees
                ours, theirs = getattr(self.config.prior, key), trained.get(key)
                if (ours is None) != (theirs is None) or (ours is not None and abs(ours - theirs) > 1e-6):
                    log.warning("%s was trained on radar priors built with prior.%s = %s, this config builds them "
                                "with %s: the model sees a prior unlike its training data", path, key, theirs, ours)
        return segmenter

    def _segment(self, rgb: np.ndarray, prior: np.ndarray) -> np.ndarray:
        if self.segmenter is None:
            if not self._told_no_model:
                log.info("no segmentation model loaded: the radar prior is the glass mask")
                self._told_no_model = True
            return prior
        mask = np.asarray(self.segmenter(rgb, prior))
        if mask.shape != prior.shape:
            raise ModelError(f"segmenter returned a mask of shape {mask.shape}, expected {prior.shape}")
        return mask.astype(bool)

    def _track(self, points_world: np.ndarray, world_from_camera: np.ndarray, beam: RadarBeam):
        """Update the pane tracks; their confirmed panes as glass points (with normals) for the grid,
        and the points of released panes whose cells the grid should forget."""
        from glassnav.tracker import View, measure_planes

        cam, cfg = self.config.camera, self.config
        sensor_xy = world_from_camera[:2, 3]
        axis = world_from_camera[:3, 2]
        view = View(tuple(sensor_xy), float(np.arctan2(axis[1], axis[0])), 2 * float(np.arctan(cam.width / (2 * cam.fx))),
                    cfg.grid.obstacle_max_range_m)
        measurements = measure_planes(points_world, sensor_xy, cfg.tracker) if len(points_world) else []
        self.tracker.update(measurements, view, beam, coarse_edges=self.segmenter is None)
        confirmed = self._confirmed_near(world_from_camera)
        height = 0.5 * (cfg.grid.min_height_m + cfg.grid.max_height_m)
        points, normals = [], []
        for track in confirmed:
            xy = segment_points(*track.segment_xy(), cfg.grid.resolution_m / 2)
            points.append(np.column_stack([xy, np.full(len(xy), height)]))
            normals.append(np.broadcast_to([np.cos(track.theta_rad), np.sin(track.theta_rad)], (len(xy), 2)))
        # A released pane forgets a band one cell either side of its line: its glass points fell on
        # both sides of a cell boundary.
        res = cfg.grid.resolution_m
        lateral = cfg.grid.release_lateral_m
        forget = [segment_points(*t.segment_xy(t.released_span_s(lateral)), res / 2)
                  + shift * res * np.array([np.cos(t.theta_rad), np.sin(t.theta_rad)])
                  for t in self.tracker.removed if t.status == "released" for shift in (-1.0, 0.0, 1.0)]
        return (confirmed, np.concatenate(points) if points else np.zeros((0, 3)),
                np.concatenate(normals) if normals else np.zeros((0, 2)), np.concatenate(forget) if forget else None)

    def _extend_tracked(self, confirmed, mask, depth_m, world_from_camera, glass, points_world, normal_xy, weight):
        """This frame's glass points plus the mask pixels it left unplaced that fall on confirmed
        panes (placement.points_on_tracked_panes), with per-point normals when any were added, and
        the points' evidence weights (added points: 1). confirmed: the panes within reach."""
        if not confirmed or not mask.any():
            return points_world, normal_xy, weight
        cfg = self.config
        panes = [(t.theta_rad, t.d_m, float(t.extent[0]), float(t.extent[1])) for t in confirmed]
        extra, which = points_on_tracked_panes(mask, depth_m, cfg.camera, cfg.glass_points, world_from_camera, panes,
                                               glass.points_camera, cfg.tracker.max_extent_gap_m,
                                               cfg.grid.obstacle_max_range_m)
        if not len(extra):
            return points_world, normal_xy, weight
        theta = np.array([p[0] for p in panes])[which]
        own = np.broadcast_to(normal_xy if normal_xy is not None else np.nan, (len(points_world), 2))
        normals = np.concatenate([own, np.column_stack([np.cos(theta), np.sin(theta)])])
        return (np.concatenate([points_world, extra]), normals,
                np.concatenate([weight, np.ones(len(extra), np.float32)]))

    def _confirmed_near(self, world_from_camera: np.ndarray) -> list:
        """Confirmed panes within reach of this frame's rays: only they are drawn, extended or used
        to place glass, so the per-frame cost follows the panes nearby, not the session's length."""
        g = self.config.grid
        reach = max(g.raytrace_max_range_m, g.obstacle_max_range_m) + self.config.tracker.max_extent_gap_m
        return self.tracker.confirmed(tuple(world_from_camera[:2, 3]), reach)

    def _beam_box(self, range_m: float | None) -> tuple[int, int, int, int] | None:
        """The radar's field of view in the image at ``range_m``, as the prior draws it."""
        if range_m is None:
            return None
        cfg = self.config
        return radar_roi(cfg.camera, self._camera_from_radar, range_m, cfg.prior.beamwidth_deg or cfg.radar.beamwidth_deg,
                         cfg.prior.mode)

    def _check_extent(self, scan, points_world: np.ndarray, world_from_base: np.ndarray) -> None:
        """Refuse a frame that would stretch the 2D map past ``grid.max_map_cells`` (a pose glitch)."""
        if self.grid is None:
            return
        xy = np.concatenate([scan.sensor_xy_m[None], scan.end_xy_m, points_world[:, :2]])
        rows, cols = self.grid.map_shape_with(xy)
        if rows * cols > self.config.grid.max_map_cells:
            raise InputError(f"pose: {world_from_base[:2, 3].round(2).tolist()} m would stretch the map to "
                             f"{rows} x {cols} cells, over grid.max_map_cells = {self.config.grid.max_map_cells}; "
                             "a pose far from the mapped area (glitch?) is refused")

    def _depth_points(self, depth_m: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
        """Every ``voxel.stride_for(fx)``-th valid depth pixel as a world point (N, 3), metres."""
        cam = self.config.camera
        return depth_points_world(depth_m, cam, world_from_camera, self.config.voxel.stride_for(cam.fx))

    def _visualize(self, rgb: np.ndarray, depth_m: np.ndarray, result: FrameResult, stamp_ns: int | None,
                   index: int) -> None:
        """Hand the frame to the visualizer; map snapshots are made only if it logs them."""
        maps = {}
        if self.grid is not None:
            maps["glass_map"] = self.grid.to_map
        if self.depth_only is not None:
            maps["depth_only_map"] = self.depth_only.to_map
        self.visualizer.log_frame(index, rgb, depth_m, result, self.config, stamp_ns=stamp_ns,
                                  tracks=self.tracker.confirmed() if self.tracker is not None else None,
                                  voxels=self.voxels, **maps)

    def _beam(self, world_from_camera: np.ndarray, detection) -> RadarBeam:
        world_from_radar = world_from_camera @ self._camera_from_radar
        ranges = detection.profile.distances_m
        return RadarBeam(origin_m=world_from_radar[:3, 3], boresight=world_from_radar[:3, 2],
                         ranges_m=tuple(p.range_m for p in detection.peaks),
                         min_range_m=max(self.config.peaks.min_range_m, float(ranges[0])),
                         max_range_m=float(ranges[-1]))

    # ---- accessors -------------------------------------------------------------------------------
    @property
    def world_from_base(self) -> np.ndarray:
        return self._world_from_base.copy()

    def grid_map(self) -> GridMap:
        """Dense snapshot of the grid (a copy: later updates do not change it)."""
        if self.grid is None:
            raise ConfigError(f"this costmap keeps no 2D grid (config.maps = {self.config.maps!r})")
        with self._lock:
            return self.grid.to_map()

    def occupancy(self) -> np.ndarray:
        """int8 (H, W) -1 unknown / 0 free / 100 occupied, row 0 at the map origin."""
        return self.grid_map().occupancy()

    def costmap(self) -> np.ndarray:
        """uint8 (H, W) nav2 costmap_2d values with inflation, 255 unknown, row 0 at the origin."""
        return costmap_from_grid(self.grid_map(), self.config.costmap)

    def export(self, out_dir) -> dict:
        """Write the maps kept into ``out_dir``; returns the paths. 2D: the nav2 map, glass keepout
        mask, costmap and .npz. 3D: ``voxels.ply`` (occupied voxel centres, glass in blue) and, with
        the pyoctomap extra, ``voxels.bt``."""
        from pathlib import Path

        from glassnav.exports import write_all, write_json

        paths = {}
        with self._lock:  # every file of one call shows the same frames
            if self.grid is not None:
                paths.update(write_all(self.grid_map(), self.config.costmap, out_dir, config_dict=self.config_dict()))
            if self.voxels is not None:
                Path(out_dir).mkdir(parents=True, exist_ok=True)
                if self.grid is None:  # no map.npz to hold the config: written beside the voxels
                    paths["config"] = write_json(Path(out_dir) / "config.json", self.config_dict())
                paths["voxels_ply"] = self.voxels.export_ply(Path(out_dir) / "voxels.ply")
                bt = self.voxels.export_octomap(Path(out_dir) / "voxels.bt")
                if bt is not None:
                    paths["voxels_bt"] = bt
        return paths

    def save_state(self, path, extra: dict | None = None):
        """Checkpoint everything that changes per frame (glassnav.state); returns the path."""
        from glassnav.state import save_state

        with self._lock:
            return save_state(self, path, extra)

    def load_state(self, path) -> dict:
        """Continue from a checkpoint of a costmap with the same configuration; returns its ``extra``."""
        from glassnav.state import load_state

        with self._lock:
            return load_state(self, path)

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)


def _camera_planes(tracks, world_from_camera: np.ndarray) -> tuple[Plane, ...]:
    """Tracked vertical panes as planes in the camera frame, normals pointing away from it."""
    rotation, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    planes = []
    for t in tracks:
        n_world = np.array([np.cos(t.theta_rad), np.sin(t.theta_rad), 0.0])
        n, offset = rotation.T @ n_world, t.d_m - float(n_world @ origin)
        if offset < 0:
            n, offset = -n, -offset
        planes.append(Plane(n, offset, "tracked"))
    return tuple(planes)


def _quad_points(track, step_m: float, span_s: tuple[float, float] | None = None) -> np.ndarray:
    """Points covering a tracked pane's quad (or its ``span_s`` along the line) every ``step_m``,
    world frame, (N, 3)."""
    xy = segment_points(*track.segment_xy(span_s), step_m)
    z0, z1 = float(track.extent[2]), float(track.extent[3])
    z = np.linspace(z0, z1, max(2, int(np.ceil((z1 - z0) / step_m)) + 1))
    return np.column_stack([np.repeat(xy, len(z), axis=0), np.tile(z, len(xy))])


def _fill_normals(normals: np.ndarray, points_world: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """Points without a known pane normal take their direction from the camera, as the grid would."""
    out = normals.copy()
    missing = np.isnan(out).any(axis=1)
    out[missing] = points_world[missing, :2] - world_from_camera[:2, 3]
    return out


class _Clock:
    def __init__(self):
        self.laps: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = (now - self._t) * 1e3
        self._t = now


_BLAS = None


def _blas_one_thread():
    """A context that limits numpy's BLAS (OpenBLAS, MKL, BLIS) to one thread, restoring it after."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")
