"""Optional rerun viewer for glassnav: what the camera, the radar and the maps saw, frame by frame.

The visualizer sits outside the core: it reads a :class:`~glassnav.glass_costmap.FrameResult` and the
inputs of the frame and never touches the costmap. ``NullVisualizer`` is the stand-in when viewing is
off; ``RerunVisualizer`` streams to a spawned viewer and/or writes a ``.rrd`` file. rerun is imported
only when a ``RerunVisualizer`` is built (the ``viz`` extra: ``pip install rerun-sdk``).

Entity paths are the constants below; :func:`blueprint` lays them out in views.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, NamedTuple

import numpy as np

from glassnav.errors import GlassnavError

# ---- entity paths ------------------------------------------------------------------------------------
WORLD = "world"
CAMERA = "world/camera"  # world_from_camera transform + pinhole (the frustum)
CAMERA_RGB = "world/camera/rgb"
CAMERA_GLASS_MASK = "world/camera/glass_mask"  # segmentation image, class GLASS_CLASS
CAMERA_RADAR_PRIOR = "world/camera/radar_prior"  # segmentation image, class PRIOR_CLASS
CAMERA_DEPTH = "world/camera/depth"
RADAR = "world/radar"  # world_from_radar transform; boresight is radar +z
RADAR_CONE = "world/radar/cone"
TRAJECTORY = "world/trajectory"
GLASS_POINTS = "world/glass_points"
GLASS_PLANES = "world/glass_planes"
VOXELS = "world/voxels"
MAP_GLASS_AWARE = "world/map/glass_aware"  # GridMap at z = 0 in the world
MAP_DEPTH_ONLY = "world/map/depth_only"
RADAR_PROFILE = "radar/profile"  # bar chart of amplitude against distance
RANGE = "radar/range_m"
RANGE_STRONGEST = "radar/range_m/strongest"  # detection.range_m: the strongest reflector
RANGE_PRIOR = "radar/range_m/prior"  # result.range_m: the d_r the prior and glass points used

# Without rr.GridMap (rerun < 0.41) the maps are 2D images outside the 3D world.
IMAGE_MAP_GLASS_AWARE = "maps/glass_aware"
IMAGE_MAP_DEPTH_ONLY = "maps/depth_only"

FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"

GLASS_CLASS, PRIOR_CLASS = 1, 2
GLASS_BLUE = (40, 120, 255)
PRIOR_ORANGE = (255, 150, 30)
# Map colours: unknown, free, occupied, glass (RGBA).
MAP_COLOURS = np.array([[128, 128, 128, 255], [250, 250, 250, 255], [20, 20, 20, 255],
                        [*GLASS_BLUE, 255]], dtype=np.uint8)
CONE_SIDES = 16
TRAJECTORY_STEP_M = 0.01  # a pose this close to the last kept one is not added


class NullVisualizer:
    """Viewing off: every call is a no-op, so the nav loop pays nothing."""

    enabled = False

    def log_frame(self, *args, **kwargs) -> bool:
        return False

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Frame(NamedTuple):
    """One log_frame call's arguments, kept for close() when it was throttled."""

    index: int
    rgb: Any
    depth_m: Any
    result: Any
    config: Any
    stamp_ns: int | None
    glass_map: Any
    depth_only_map: Any
    tracks: Any
    voxels: Any


class RerunVisualizer:
    """Logs glassnav frames to rerun: a spawned viewer (``spawn=True``) and/or an ``.rrd`` file.

    Frames arriving faster than ``max_rate_hz`` (by ``clock``, seconds) are skipped; the maps are still
    logged on every ``map_every_n``-th skipped frame so they never go stale, and the trajectory keeps
    every pose. ``maps_every_logged``: the maps (the costliest entities: both grids and the voxel map)
    go with every Nth logged frame only, for recordings of long replays. Logging only queues data for
    rerun's background sender: it never waits on the viewer.
    Call :meth:`close` (or use ``with``) to flush the recording before reading the ``.rrd``.
    """

    enabled = True

    def __init__(self, recording_name: str = "glassnav", spawn: bool = False, rrd_path=None,
                 max_rate_hz: float = 10.0, map_every_n: int = 5, maps_every_logged: int = 1,
                 voxel_size_m: float = 0.10,
                 clock: Callable[[], float] = time.monotonic):
        try:
            import rerun as rr
        except ImportError:
            raise GlassnavError("the viewer needs rerun: pip install 'rerun-sdk>=0.41'") from None
        self._rr = rr
        self._has_gridmap = hasattr(rr, "GridMap")
        self.rec = rr.RecordingStream(recording_name)
        if rrd_path is not None:
            self.rec.save(str(rrd_path), default_blueprint=blueprint(self._has_gridmap))
        if spawn:
            self.rec.spawn(default_blueprint=blueprint(self._has_gridmap))
        self.min_period_s = 0.0 if not max_rate_hz or max_rate_hz <= 0 else 1.0 / max_rate_hz
        self.map_every_n = max(1, int(map_every_n))
        self.maps_every_logged = max(1, int(maps_every_logged))
        self.voxel_size_m = float(voxel_size_m)
        self._clock = clock
        self._last_logged_s: float | None = None
        self._skipped_in_row = 0
        self._positions: list[np.ndarray] = []
        self._static_done = False
        self.frames_logged = 0
        self.frames_skipped = 0
        self._last = None  # (log_frame's arguments, frame logged, maps logged) of the latest frame
        self._closed = False

    # ---- the one verb ----------------------------------------------------------------------------
    def log_frame(self, index: int, rgb: np.ndarray, depth_m: np.ndarray, result, config,
                  stamp_ns: int | None = None, glass_map=None, depth_only_map=None, tracks=None,
                  voxels=None) -> bool:
        """Log one frame; True when it was logged in full, False when throttled.

        rgb uint8 (H, W, 3); depth_m float metres (H, W); result a FrameResult; config the
        GlassnavConfig used. glass_map / depth_only_map: GridMap snapshots, or callables that make one
        (called only when the maps are logged). tracks: objects with
        ``quad_world()`` -> (4, 3) corners in order (e.g. GlassPlaneTracker.confirmed()). voxels: a
        VoxelMap, or (centres (M, 3), is_glass (M,)[, size_m]). What is left out (None) keeps its
        last logged state in the viewer; an empty ``tracks`` clears the planes. ``close()`` logs the
        last frame in full, maps included, if it was throttled or its maps were not due.
        """
        frame = _Frame(index, rgb, depth_m, result, config, stamp_ns, glass_map, depth_only_map, tracks, voxels)
        world_from_base = np.asarray(result.world_from_base, dtype=np.float64)
        position = world_from_base[:3, 3].copy()
        # Standing still adds nothing: keeps the strip, re-sent every frame, short on long runs.
        if not self._positions or np.linalg.norm(position - self._positions[-1]) >= TRAJECTORY_STEP_M:
            self._positions.append(position)
        now = self._clock()
        due = self._last_logged_s is None or now - self._last_logged_s >= self.min_period_s
        if not due:
            self.frames_skipped += 1
            self._skipped_in_row += 1
            maps_given = glass_map is not None or depth_only_map is not None
            logged_maps = maps_given and self._skipped_in_row % self.map_every_n == 0
            if logged_maps:
                self._set_time(index, stamp_ns)
                self._log_maps(glass_map, depth_only_map, frame.voxels)
            self._last = (frame, False, logged_maps)
            return False
        self._last_logged_s = now
        self._skipped_in_row = 0
        self._log_full(frame, maps=self.frames_logged % self.maps_every_logged == 0)
        return True

    def _log_full(self, frame: "_Frame", maps: bool) -> None:
        index, rgb, depth_m, result, config, stamp_ns, glass_map, depth_only_map, tracks, voxels = frame
        world_from_base = np.asarray(result.world_from_base, dtype=np.float64)
        if not self._static_done:
            self._log_static(config)
        self._set_time(index, stamp_ns)

        world_from_camera = world_from_base @ np.asarray(config.base_from_camera, dtype=np.float64)
        world_from_radar = world_from_camera @ np.asarray(config.camera_from_radar, dtype=np.float64)
        self._log_camera(world_from_camera, rgb, depth_m, result.glass_mask, result.radar_prior)
        self._log_radar(world_from_radar, result, config.radar.beamwidth_deg)
        self._log_world(result.glass_points_world, tracks)
        if maps:
            self._log_maps(glass_map, depth_only_map, voxels)
        self.frames_logged += 1
        self._last = (frame, True, maps)

    def close(self) -> None:
        """Log the last frame in full if it was not (throttled, or its maps not due), so the viewer
        ends on the final state; then flush everything queued and close the sinks (the .rrd is
        complete afterwards)."""
        if not self._closed:
            if self._last is not None:
                frame, frame_logged, maps_logged = self._last
                if not frame_logged:
                    self._log_full(frame, maps=True)
                elif not maps_logged:
                    self._set_time(frame.index, frame.stamp_ns)
                    self._log_maps(frame.glass_map, frame.depth_only_map, frame.voxels)
                self._last = None
            self.rec.flush()
            self.rec.disconnect()
            self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- small log_* functions -------------------------------------------------------------------
    def _set_time(self, index: int, stamp_ns: int | None) -> None:
        self.rec.set_time(FRAME_TIMELINE, sequence=int(index))
        if stamp_ns is not None:
            self.rec.set_time(TIME_TIMELINE, timestamp=np.datetime64(int(stamp_ns), "ns"))
        else:  # no stamp: not on the time line at all, rather than at the last frame's time
            self.rec.disable_timeline(TIME_TIMELINE)

    def _log_static(self, config) -> None:
        log_static(self.rec, config)
        self._static_done = True

    def _log_camera(self, world_from_camera, rgb, depth_m, glass_mask, radar_prior) -> None:
        log_transform(self.rec, CAMERA, world_from_camera)
        log_rgb_with_masks(self.rec, rgb, glass_mask, radar_prior)
        log_depth(self.rec, depth_m)

    def _log_radar(self, world_from_radar, result, beamwidth_deg: float) -> None:
        log_transform(self.rec, RADAR, world_from_radar)
        profile = result.detection.profile
        log_radar_profile(self.rec, profile.distances_m, profile.amplitude)
        log_ranges(self.rec, result.detection.range_m, result.range_m)
        cone_range_m = result.detection.range_m or float(profile.distances_m[-1])
        log_radar_cone(self.rec, cone_range_m, beamwidth_deg, hit=result.detection.range_m is not None)

    def _log_world(self, glass_points_world, tracks) -> None:
        log_trajectory(self.rec, np.asarray(self._positions))
        log_glass_points(self.rec, glass_points_world)
        if tracks is not None:
            log_glass_planes(self.rec, [np.asarray(t.quad_world(), dtype=np.float32) for t in tracks])

    def _log_maps(self, glass_map, depth_only_map, voxels=None) -> None:
        """The maps, the costliest entities: the two grids and the voxel map."""
        if voxels is not None:
            if hasattr(voxels, "occupied"):  # a VoxelMap
                voxels = (*voxels.occupied(), voxels.config.resolution_m)
            log_voxels(self.rec, voxels, self.voxel_size_m)
        for path_3d, path_2d, grid in ((MAP_GLASS_AWARE, IMAGE_MAP_GLASS_AWARE, glass_map),
                                       (MAP_DEPTH_ONLY, IMAGE_MAP_DEPTH_ONLY, depth_only_map)):
            if callable(grid):  # a snapshot made only now that it is logged
                grid = grid()
            if grid is not None:
                log_grid_map(self.rec, path_3d if self._has_gridmap else path_2d, grid, self._has_gridmap)


# ---- log_* functions: one rerun archetype each, reusable from scripts ------------------------------------
def log_static(rec, config) -> None:
    """World axes, pinhole intrinsics, mask classes and series styles: logged once."""
    import rerun as rr

    cam = config.camera
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    # OpenCV puts pixel centres at integers, rerun at +0.5: the same principal point is cx + 0.5 there
    rec.log(CAMERA, rr.Pinhole(focal_length=[cam.fx, cam.fy], principal_point=[cam.cx + 0.5, cam.cy + 0.5],
                               width=cam.width, height=cam.height, camera_xyz=rr.ViewCoordinates.RDF,
                               image_plane_distance=0.5), static=True)
    rec.log(CAMERA, rr.AnnotationContext([(0, "background", (0, 0, 0, 0)),
                                          (GLASS_CLASS, "glass", (*GLASS_BLUE, 255)),
                                          (PRIOR_CLASS, "radar prior", (*PRIOR_ORANGE, 255))]), static=True)
    rec.log(RANGE_STRONGEST, rr.SeriesLines(colors=[(200, 60, 60)], names=["strongest reflector"]),
            static=True)
    rec.log(RANGE_PRIOR, rr.SeriesLines(colors=[GLASS_BLUE], names=["d_r used by the prior"]), static=True)


def log_transform(rec, path: str, parent_from_child: np.ndarray) -> None:
    """A 4x4 rigid transform (e.g. world_from_camera) on the entity at ``path``."""
    import rerun as rr

    rec.log(path, rr.Transform3D(translation=parent_from_child[:3, 3], mat3x3=parent_from_child[:3, :3]))


def log_rgb_with_masks(rec, rgb: np.ndarray, glass_mask: np.ndarray, radar_prior: np.ndarray) -> None:
    """The colour image with the glass mask and the radar prior as translucent segmentation layers."""
    import rerun as rr

    rec.log(CAMERA_RGB, rr.Image(np.ascontiguousarray(rgb), color_model="RGB"))
    prior_ids = np.asarray(radar_prior, bool).astype(np.uint8) * PRIOR_CLASS
    glass_ids = np.asarray(glass_mask, bool).astype(np.uint8) * GLASS_CLASS
    rec.log(CAMERA_RADAR_PRIOR, rr.SegmentationImage(prior_ids, opacity=0.35, draw_order=1.0))
    rec.log(CAMERA_GLASS_MASK, rr.SegmentationImage(glass_ids, opacity=0.5, draw_order=2.0))


def log_depth(rec, depth_m: np.ndarray) -> None:
    """Float metres; NaN/inf/0 read as no depth."""
    import rerun as rr

    depth = np.asarray(depth_m, dtype=np.float32)
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    rec.log(CAMERA_DEPTH, rr.DepthImage(depth, meter=1.0, colormap=rr.components.Colormap.Turbo))


def log_radar_profile(rec, distances_m: np.ndarray, amplitude: np.ndarray) -> None:
    import rerun as rr

    rec.log(RADAR_PROFILE, rr.BarChart(np.asarray(amplitude, dtype=np.float64),
                                       abscissa=np.asarray(distances_m, dtype=np.float64)))


def log_ranges(rec, strongest_m: float | None, prior_m: float | None) -> None:
    """Peak ranges over time; a frame with no reflector leaves a gap in the line."""
    import rerun as rr

    for path, value in ((RANGE_STRONGEST, strongest_m), (RANGE_PRIOR, prior_m)):
        if value is not None:
            rec.log(path, rr.Scalars(float(value)))


def radar_cone_segments(range_m: float, beamwidth_deg: float, sides: int = CONE_SIDES) -> np.ndarray:
    """(2 * sides, 2, 3) segments in the radar frame (+z boresight): rays from the apex at half the
    beamwidth out to ``range_m``, and the rim joining their ends."""
    half = math.radians(beamwidth_deg) / 2.0
    phi = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False)
    rim = range_m * np.stack([math.sin(half) * np.cos(phi), math.sin(half) * np.sin(phi),
                              np.full(sides, math.cos(half))], axis=1)
    rays = np.stack([np.zeros_like(rim), rim], axis=1)
    ring = np.stack([rim, np.roll(rim, -1, axis=0)], axis=1)
    return np.concatenate([rays, ring]).astype(np.float32)


def log_radar_cone(rec, range_m: float, beamwidth_deg: float, hit: bool) -> None:
    """The beam out to the peak range (orange) or to the maximum range when nothing reflected (grey)."""
    import rerun as rr

    colour = PRIOR_ORANGE if hit else (150, 150, 150)
    rec.log(RADAR_CONE, rr.LineStrips3D(radar_cone_segments(range_m, beamwidth_deg), colors=[colour],
                                        radii=0.005))


def log_trajectory(rec, positions_world: np.ndarray) -> None:
    """(N, 3) past base positions in the world, oldest first."""
    import rerun as rr

    # Always a strip (one point on the first frame): another archetype here would linger in the view.
    rec.log(TRAJECTORY, rr.LineStrips3D([positions_world.astype(np.float32).reshape(-1, 3)],
                                        colors=[(255, 200, 0)], radii=0.01))


def log_glass_points(rec, points_world: np.ndarray) -> None:
    import rerun as rr

    rec.log(GLASS_POINTS, rr.Points3D(np.asarray(points_world, dtype=np.float32).reshape(-1, 3),
                                      colors=[GLASS_BLUE], radii=0.01))


def log_glass_planes(rec, quads_world: list[np.ndarray]) -> None:
    """Tracked panes as translucent quads, two triangles each (corners in order around the quad)."""
    import rerun as rr

    if not quads_world:
        rec.log(GLASS_PLANES, rr.Clear(recursive=False))
        return
    vertices = np.concatenate([q.reshape(4, 3) for q in quads_world])
    base = 4 * np.arange(len(quads_world))[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.uint32)
    rec.log(GLASS_PLANES, rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                    albedo_factor=(*GLASS_BLUE, 110)))


def log_voxels(rec, voxels, default_size_m: float) -> None:
    """(centres (M, 3), is_glass (M,)[, size_m]) as cubes: glass blue, the rest grey."""
    import rerun as rr

    centres, is_glass = np.asarray(voxels[0], dtype=np.float32).reshape(-1, 3), np.asarray(voxels[1], bool)
    size_m = float(voxels[2]) if len(voxels) > 2 else default_size_m
    colours = np.where(is_glass[:, None], np.array([*GLASS_BLUE, 200], np.uint8),
                       np.array([160, 160, 160, 120], np.uint8))
    rec.log(VOXELS, rr.Boxes3D(centers=centres, sizes=[[size_m] * 3], colors=colours,
                               fill_mode=rr.components.FillMode.Solid))


def map_rgba(grid) -> np.ndarray:
    """(H, W, 4) uint8 colours of a GridMap, row 0 at the origin: unknown grey, free white, occupied
    black, held glass blue."""
    occupancy = grid.occupancy()
    index = np.zeros(occupancy.shape, dtype=np.intp)  # unknown
    index[occupancy == 0] = 1
    index[occupancy == 100] = 2
    index[grid.glass_mask()] = 3
    return MAP_COLOURS[index]


def log_grid_map(rec, path: str, grid, as_grid_map: bool = True) -> None:
    """A GridMap placed in the world (rr.GridMap), or as a 2D image with north up when unavailable."""
    import rerun as rr

    # rerun draws an image's row 0 at the top, as GridMap does (its translation is the lower-left corner):
    # rows reversed, so row 0 of the map (the origin, lowest y) is the bottom row.
    rgba = np.ascontiguousarray(map_rgba(grid)[::-1])
    if not as_grid_map:
        rec.log(path, rr.Image(rgba, color_model="RGBA"))
        return
    height, width = rgba.shape[:2]
    rec.log(path, rr.GridMap(data=rgba.tobytes(),
                             format=rr.components.ImageFormat(width=width, height=height, color_model="RGBA",
                                                              channel_datatype="U8"),
                             cell_size=grid.resolution_m,
                             translation=[grid.origin_xy_m[0], grid.origin_xy_m[1], 0.0], opacity=0.8))


# ---- layout, declared apart from the logging ---------------------------------------------------------
def blueprint(with_grid_map: bool | None = None):
    """Camera + masks and depth on the left, radar plots below them, the 3D world on the right, and the
    glass-aware and depth-only maps side by side under it."""
    import rerun as rr
    import rerun.blueprint as rrb

    if with_grid_map is None:
        with_grid_map = hasattr(rr, "GridMap")
    if with_grid_map:
        maps = rrb.Horizontal(rrb.Spatial3DView(origin=MAP_GLASS_AWARE, name="glass-aware map"),
                              rrb.Spatial3DView(origin=MAP_DEPTH_ONLY, name="depth-only map"))
    else:
        maps = rrb.Horizontal(rrb.Spatial2DView(origin=IMAGE_MAP_GLASS_AWARE, name="glass-aware map"),
                              rrb.Spatial2DView(origin=IMAGE_MAP_DEPTH_ONLY, name="depth-only map"))
    camera = rrb.Vertical(
        rrb.Spatial2DView(origin=CAMERA, contents=[CAMERA_RGB, CAMERA_RADAR_PRIOR, CAMERA_GLASS_MASK],
                          name="RGB + glass mask + radar prior"),
        rrb.Spatial2DView(origin=CAMERA, contents=[CAMERA_DEPTH], name="depth"),
        rrb.BarChartView(origin=RADAR_PROFILE, name="radar range profile"),
        rrb.TimeSeriesView(origin=RANGE, name="radar peak range (m)"),
        row_shares=[3, 3, 2, 2])
    world = rrb.Vertical(
        rrb.Spatial3DView(origin=WORLD, contents=["+ world/**", f"- {MAP_DEPTH_ONLY}"], name="world"),
        maps, row_shares=[3, 2])
    return rrb.Blueprint(rrb.Horizontal(camera, world, column_shares=[2, 3]), collapse_panels=True)


def make_visualizer(rerun: bool = False, rrd: str | None = None, **kwargs):
    """A RerunVisualizer when a viewer (``rerun``) or an ``.rrd`` file (``rrd``) is asked for, else a
    NullVisualizer. Extra keyword arguments go to RerunVisualizer."""
    if not rerun and not rrd:
        return NullVisualizer()
    return RerunVisualizer(spawn=rerun, rrd_path=rrd, **kwargs)
