"""Map quality against a scene's ground truth, for glassnav and its baselines on identical input.

Which cells count: only those the sensors could have observed. From every pose of the trajectory,
rays are cast on the ground-truth map across the camera's horizontal field of view out to the grid's
obstacle range; a ray stops at the first ground-truth obstacle, glass included (every sensor here
sees a pane's surface: the radar always, the camera where the segmenter finds it) and that cell
counts. So a wall behind a pane is not expected, nor the back of a room the camera never faced.

Metrics (:func:`map_metrics`), over the observable cells:

* glass recall: share of ground-truth glass cells the map marks occupied within one cell;
* opaque recall: the same for opaque obstacle cells (walls, furniture, window sills, frame posts:
  the ground truth's glass cells are those whose only obstacle in the height band is a pane,
  ``sim.ground_truth``);
* false obstacles: occupied cells farther than one cell from every ground-truth obstacle, over the
  observable cells farther than one cell from every ground-truth obstacle;
* IoU of occupied cells, with the same one-cell tolerance: TP / (TP + FN + FP), TP the truth
  obstacle cells with a map obstacle within one cell, FN the others, FP the map obstacles with no
  truth obstacle within one cell;
* unknown: share of the observable cells the map leaves unknown.

Methods (:data:`METHODS`), all fed the same rendered frames: ``depth_only`` (glassnav's grid with
glass handling off, what nav2's obstacle layer does), ``octomap`` (pyoctomap's insertPointCloud of
every valid depth pixel, where glassnav's scan reads one in ``depth_stride`` along each axis, at the
same resolution and obstacle range, classified by the same thresholds and projected to 2D over the
same height band; :func:`run_octomap`), ``prior``
(the radar prior as the glass mask), ``prior_tracker``, ``model`` (the shipped segmenter) and
``model_tracker``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glassnav.config import CameraConfig, GlassnavConfig, GridConfig, ModelConfig
from glassnav.errors import ConfigError, GlassnavError, InputError
from glassnav.gridmap import GridMap
from glassnav.metrics import check_resolution, lookup

log = logging.getLogger("glassnav")

METHODS = ("depth_only", "octomap", "prior", "prior_tracker", "model", "model_tracker")
#: Methods whose input does not depend on the lighting (depth and radar are rendered independently of
#: it), evaluated once per scene; the model methods run under every lighting condition.
LIGHTING_FREE = ("depth_only", "octomap", "prior", "prior_tracker")


# ---- observability and metrics ---------------------------------------------------------------------
def visible_cells(truth: GridMap, world_from_cameras: list[np.ndarray], camera: CameraConfig,
                  max_range_m: float) -> np.ndarray:
    """(H, W) bool on ``truth``'s grid: cells some pose's camera could have observed (module docstring)."""
    res = truth.resolution_m
    blocked = truth.occupied_mask()
    visible = np.zeros(truth.shape, bool)
    half_fov = math.atan(camera.width / (2 * camera.fx))
    n_rays = max(16, int(math.ceil(2 * half_fov * max_range_m / (0.5 * res))))
    steps = np.arange(0.0, max_range_m, 0.5 * res)
    for pose in world_from_cameras:
        axis = pose[:3, 2]
        yaw = math.atan2(axis[1], axis[0])
        angles = yaw + np.linspace(-half_fov, half_fov, n_rays)
        xy = pose[:2, 3][None, None, :] + steps[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None]
        rc = truth.cell_of(xy.reshape(-1, 2)).reshape(n_rays, len(steps), 2)
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < truth.shape[0]) & (rc[..., 1] >= 0) & (rc[..., 1] < truth.shape[1])
        r, c = np.clip(rc[..., 0], 0, truth.shape[0] - 1), np.clip(rc[..., 1], 0, truth.shape[1] - 1)
        hit = blocked[r, c] & inside
        # A ray sees every sample up to and including its first obstacle; none after it, none outside.
        first = np.where(hit.any(axis=1), hit.argmax(axis=1), len(steps) - 1)
        seen = (np.arange(len(steps))[None, :] <= first[:, None]) & np.minimum.accumulate(inside, axis=1)
        visible[r[seen], c[seen]] = True
    return visible


def map_metrics(truth: GridMap, grid: GridMap, visible: np.ndarray, tolerance_cells: int = 1) -> dict:
    """The metrics of the module docstring for ``grid`` against ``truth`` over ``visible`` cells."""
    import cv2

    if visible.shape != truth.shape:
        raise InputError(f"visible must have the truth's shape {truth.shape}, got {visible.shape}")
    check_resolution(truth, grid)
    rows, cols = np.nonzero(visible)
    rc, inside = lookup(truth, visible, grid)
    occ = np.zeros(len(rows), bool)
    near = np.zeros(len(rows), bool)
    unknown = np.ones(len(rows), bool)
    occ[inside] = grid.occupied_mask()[rc[inside, 0], rc[inside, 1]]
    near[inside] = grid.occupied_near(rc[inside, 0], rc[inside, 1], tolerance_cells)
    unknown[inside] = grid.occupancy()[rc[inside, 0], rc[inside, 1]] == -1
    t_occ = truth.occupied_mask()[rows, cols]
    t_glass = truth.glass_mask()[rows, cols]
    k = 2 * tolerance_cells + 1
    t_near = cv2.dilate(truth.occupied_mask().astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)[rows, cols]
    opaque = t_occ & ~t_glass
    far_free = ~t_near  # free in the truth and not next to an obstacle
    tp, fn, fp = (near & t_occ).sum(), (~near & t_occ).sum(), (occ & ~t_near).sum()

    def share(hit, of):
        return float((hit & of).sum() / of.sum()) if of.any() else float("nan")

    return {"glass_recall": share(near, t_glass), "opaque_recall": share(near, opaque),
            "false_obstacles": share(occ, far_free), "iou": float(tp / (tp + fn + fp)) if tp + fn + fp else float("nan"),
            "unknown": float(unknown.mean()) if len(unknown) else float("nan"),
            "glass_cells": int(t_glass.sum()), "opaque_cells": int(opaque.sum()), "observable_cells": int(len(rows))}


# ---- running the methods on the same frames -----------------------------------------------------------
@dataclass(frozen=True)
class SimFrame:
    rgb: np.ndarray
    depth: np.ndarray
    radar: np.ndarray
    world_from_base: np.ndarray


def render_frames(scene, size: tuple[int, int], max_frames: int | None = None):
    """The scene's trajectory rendered in memory: (rig, [SimFrame])."""
    from glassnav.sim.geometry import build
    from glassnav.sim.simulate import Rig, poses, render_frame

    rig = Rig.for_scene(scene, size)
    geometry = build(scene)
    frames = []
    for i, pose in enumerate(poses(scene, max_frames)):
        frame, iq = render_frame(geometry, scene, rig, pose, i)
        frames.append(SimFrame(frame.rgb, frame.depth, iq, pose))
    return rig, frames


def rig_config(rig, **changes) -> GlassnavConfig:
    """The config of a simulator rig; the segmenter is handed in by the caller (none: the prior)."""
    config = GlassnavConfig(camera=rig.camera, radar=rig.radar, base_from_camera=rig.base_from_camera.tolist(),
                            camera_from_radar=rig.camera_from_radar.tolist(), model=ModelConfig(path="none"))
    return dataclasses.replace(config, **changes)


def run_glassnav(frames: list, config: GlassnavConfig, segmenter=None) -> tuple[GridMap, dict]:
    """Replay ``frames`` through GlassCostmap; the final map and the median ms of every stage."""
    from glassnav.glass_costmap import GlassCostmap

    costmap = GlassCostmap(config, segmenter=segmenter)
    laps: dict[str, list[float]] = {}
    totals = []
    for f in frames:
        t0 = time.perf_counter()
        result = costmap.update(f.rgb, f.depth, f.radar, f.world_from_base)
        totals.append((time.perf_counter() - t0) * 1e3)
        for stage, ms in result.timings_ms.items():
            laps.setdefault(stage, []).append(ms)
    timings = {k: float(np.median(v)) for k, v in laps.items()}
    timings["total"] = float(np.median(totals))
    return costmap.grid_map(), timings


def run_octomap(frames: list, config: GlassnavConfig) -> tuple[GridMap, dict]:
    """OctoMap from every valid depth pixel, projected to 2D over the grid's height band.

    Rays are cut at the grid's ``obstacle_max_range_m`` (OctoMap has one range for marking and
    clearing; glassnav marks obstacles to that range). Each voxel is classified with the grid's own
    thresholds (nav2's 0.65 occupied / 0.196 free), not OctoMap's 0.5, so both maps leave a cell
    with undecided evidence unknown: a column is occupied when a voxel in the band is, else free
    when one is, else unknown (``project_voxels``)."""
    try:
        import pyoctomap
    except ImportError:
        raise GlassnavError("the OctoMap baseline needs pyoctomap: pip install 'glassnav[bench]'") from None
    from glassnav.bench import depth_cloud_world

    g = config.grid
    tree = pyoctomap.OcTree(g.resolution_m)
    times = []
    for f in frames:
        cloud, origin = depth_cloud_world(f.depth, config, f.world_from_base)
        t0 = time.perf_counter()
        tree.insertPointCloud(cloud, origin, max_range=g.obstacle_max_range_m)
        times.append((time.perf_counter() - t0) * 1e3)
    centres, log_odds = octomap_voxels(tree)
    return project_voxels(centres, log_odds, g), {"total": float(np.median(times))}


def octomap_voxels(tree) -> tuple[np.ndarray, np.ndarray]:
    """Every voxel of a pyoctomap tree at its resolution: centres (N, 3) m and log-odds (N,).

    A leaf the tree pruned (eight equal children merged) covers 2^k voxels a side; it is expanded
    to their centres, each with the leaf's log-odds."""
    res = tree.getResolution()
    leaves = [(*leaf.getCoordinate(), leaf.getSize(), leaf.current_node.getLogOdds()) for leaf in tree.begin_leafs()]
    if not leaves:
        return np.zeros((0, 3)), np.zeros(0)
    table = np.array(leaves, np.float64)
    centres, log_odds = [], []
    sides = np.rint(table[:, 3] / res).astype(np.int64)
    for side in np.unique(sides):
        rows = table[sides == side]
        offsets = (np.arange(side) + 0.5) * res - side * res / 2
        grid = np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 3)
        centres.append((rows[:, None, :3] + grid[None]).reshape(-1, 3))
        log_odds.append(np.repeat(rows[:, 4], len(grid)))
    return np.concatenate(centres), np.concatenate(log_odds)


def project_voxels(centres_xyz: np.ndarray, log_odds: np.ndarray, grid: GridConfig) -> GridMap:
    """Voxel centres (world frame, m) and their log-odds -> a 2D GridMap over ``grid``'s height band.

    By the grid's thresholds, a cell is occupied when one of its voxels in the band is, free when
    none is and one is free, and otherwise (every voxel undecided) observed but unknown."""
    res = grid.resolution_m
    pts = np.asarray(centres_xyz, float).reshape(-1, 3)
    lo_odds = np.asarray(log_odds, np.float32).reshape(-1)
    keep = (pts[:, 2] >= grid.min_height_m) & (pts[:, 2] <= grid.max_height_m)
    pts, lo_odds = pts[keep], lo_odds[keep]
    allp = np.concatenate([pts, np.zeros((1, 3))])
    lo = np.floor(allp[:, :2].min(axis=0) / res).astype(int) - 1
    hi = np.floor(allp[:, :2].max(axis=0) / res).astype(int) + 2
    shape = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
    cells = np.floor(pts[:, :2] / res).astype(int) - lo
    at = (cells[:, 1], cells[:, 0])
    highest, lowest = np.full(shape, -np.inf, np.float32), np.full(shape, np.inf, np.float32)
    np.maximum.at(highest, at, lo_odds)
    np.minimum.at(lowest, at, lo_odds)
    observed = np.isfinite(highest)
    # Occupied if a voxel is, else free if a voxel is (the band's other voxels undecided: as a 2D
    # projection of an OctoMap, octomap_server's, reads them), else unknown.
    cell = np.where(highest >= grid.occupied_logodds, highest,
                    np.where(lowest <= grid.free_logodds, lowest, highest))
    return GridMap(log_odds=np.where(observed, cell, 0.0).astype(np.float32),
                   glass=np.zeros(shape, np.float32), observed=observed,
                   origin_xy_m=(float(lo[0] * res), float(lo[1] * res)), resolution_m=res,
                   occupied_logodds=grid.occupied_logodds, free_logodds=grid.free_logodds,
                   glass_threshold=grid.glass_threshold)


class _MaskCache:
    """Runs the segmenter on the first pass over the frames and replays its masks, in order, on later
    passes (the model with and without the tracker see the same frames); later passes are charged the
    first pass's network time."""

    def __init__(self, segmenter):
        self.segmenter, self.masks, self.i, self.segment_ms = segmenter, [], 0, None

    def __call__(self, rgb, prior):
        if self.i < len(self.masks) and self.segment_ms is not None:
            mask = self.masks[self.i]
        else:
            mask = self.segmenter(rgb, prior)
            self.masks.append(mask)
        self.i += 1
        return mask

    def with_network_time(self, timing: dict) -> dict:
        if self.segment_ms is None:  # the first pass: remember what the network cost
            self.segment_ms = timing["segment"]
        else:
            timing = {**timing, "total": timing["total"] - timing["segment"] + self.segment_ms,
                      "segment": self.segment_ms}
        self.i = 0
        return timing


def method_config(method: str, base: GlassnavConfig) -> GlassnavConfig:
    return dataclasses.replace(base, glass=method != "depth_only", tracking=method.endswith("_tracker"))


def evaluate_scene(scene, size: tuple[int, int] = (320, 240), lightings: tuple[str, ...] | None = None,
                   methods: tuple[str, ...] = METHODS, segmenter=None, max_frames: int | None = None,
                   keep_maps: bool = False) -> list[dict]:
    """Every method on ``scene`` (its lighting-free methods once, the model ones per lighting).

    Returns rows {"scene", "lighting", "method", metrics..., "timing_ms": {...}, "frames"} (plus
    "map": the GridMap when ``keep_maps``).
    """
    from glassnav.sim.ground_truth import ground_truth_map

    lightings = lightings or (scene.lighting,)
    rows = []
    truth = visible = None
    for k, lighting in enumerate(lightings):
        lit = scene.with_lighting(lighting)
        rig, frames = render_frames(lit, size, max_frames)
        config = rig_config(rig)
        if truth is None:
            truth = ground_truth_map(scene, config.grid)
            cams = [f.world_from_base @ rig.base_from_camera for f in frames]
            visible = visible_cells(truth, cams, config.camera, config.grid.obstacle_max_range_m)
        masks = _MaskCache(segmenter) if segmenter is not None else None
        for method in methods:
            if method in LIGHTING_FREE and k > 0:
                continue
            if method.startswith("model") and segmenter is None:
                continue
            if method == "octomap":
                grid, timing = run_octomap(frames, config)
            else:
                seg = masks if method.startswith("model") else None
                grid, timing = run_glassnav(frames, method_config(method, config), seg)
                if seg is not None:
                    timing = masks.with_network_time(timing)
            row = {"scene": scene.name, "lighting": lighting if method not in LIGHTING_FREE else "any",
                   "method": method, "frames": len(frames), **map_metrics(truth, grid, visible), "timing_ms": timing}
            if keep_maps:
                row["map"], row["truth"] = grid, truth
            rows.append(row)
    return rows


# ---- glassnav evaluate-map ---------------------------------------------------------------------------
def evaluate_map(result_dir: str | os.PathLike, scene_path: str | os.PathLike, size: tuple[int, int] | None = None) -> dict:
    """Metrics of a replay's ``map.npz`` against a scene file. The observable cells come from the poses
    and camera of the session that was replayed (``summary.json`` names it) when it can be opened, else
    from the scene's trajectory and rig."""
    from glassnav.exports import load_map
    from glassnav.sim.ground_truth import ground_truth_map
    from glassnav.sim.library import resolve
    from glassnav.sim.simulate import Rig, poses

    result = Path(result_dir)
    if not result.exists():
        raise InputError(f"{result}: no such replay output folder or map file")
    path = result / "map.npz" if result.is_dir() else result
    grid = load_map(path)
    if not isinstance(grid, GridMap):  # a nav2 map: its cells as occupied / free / unknown
        grid = _grid_of_nav2(grid, path)
    scene = resolve(str(scene_path))
    rig = Rig.for_scene(scene, size)
    config = rig_config(rig)
    used_grid, config_from = _replay_grid_config(path)
    config = dataclasses.replace(config, grid=dataclasses.replace(used_grid or config.grid,
                                                                  resolution_m=grid.resolution_m))
    truth = ground_truth_map(scene, config.grid)
    camera, cams, source = config.camera, [p @ rig.base_from_camera for p in poses(scene)], "scene trajectory"
    session = _replayed_session(result if result.is_dir() else result.parent)
    if session is not None and (recorded := _simulated_scene_name(session.root)) not in (None, scene.name):
        log.warning("%s was simulated from scene %r, not %r: the map is scored against another scene",
                    session.root, recorded, scene.name)
    if session is not None:
        world_from_base = [r.world_from_base for r in session.records if r.world_from_base is not None]
        if world_from_base:
            camera, source = session.camera, f"session {session.root}"
            cams = [p @ session.base_from_camera for p in world_from_base]
    visible = visible_cells(truth, cams, camera, config.grid.obstacle_max_range_m)
    return {"map": str(path), "scene": scene.name, "poses_from": source, "grid_config_from": config_from,
            **map_metrics(truth, grid, visible)}


def _replay_grid_config(path: Path) -> tuple[GridConfig | None, str]:
    """The grid config a map was built with: stored in the ``.npz``, else the replay's ``config.json``
    beside the map; the height band and obstacle range of the truth and of the observable cells follow it.
    (None, "defaults") when neither holds one."""
    from glassnav.exports import read_npz_config

    stored, source = None, "defaults"
    if path.suffix == ".npz":
        stored, source = read_npz_config(path), str(path)
    if stored is None and (path.parent / "config.json").is_file():
        source = str(path.parent / "config.json")
        try:
            stored = json.loads((path.parent / "config.json").read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"{source}: cannot read the replay's config: {exc}") from None
    if stored is None:
        return None, "defaults"
    try:
        if not isinstance(stored, dict):
            raise ConfigError("expected a JSON object holding the replay's config")
        return GlassnavConfig.from_dict(stored).grid, source
    except ConfigError as exc:
        if source == str(path):  # the map's own record of its config
            raise InputError(f"{source}: the stored config is not a glassnav config: {exc}") from None
        log.warning("%s is not a glassnav config (%s); scoring with the default grid config", source, exc)
        return None, f"defaults ({source} is not a glassnav config)"


def _grid_of_nav2(nav2, path: Path) -> GridMap:
    """A GridMap of a nav2 map's cells (100 occupied, 0 free, -1 not observed; the glass layer is not
    in a nav2 map, and map metrics do not need it)."""
    if abs(nav2.yaw) > 1e-9:
        raise InputError(f"{path}: a rotated map (origin yaw {nav2.yaw}) cannot be scored; expected yaw 0")
    grid = GridConfig(resolution_m=nav2.resolution_m)
    occ = np.asarray(nav2.occupancy)
    log_odds = np.where(occ >= 50, grid.clamp_max, np.where(occ >= 0, grid.clamp_min, 0.0)).astype(np.float32)
    return GridMap(log_odds=log_odds, glass=np.zeros(occ.shape, np.float32), observed=occ >= 0,
                   origin_xy_m=tuple(nav2.origin_xy_m), resolution_m=nav2.resolution_m,
                   occupied_logodds=grid.occupied_logodds, free_logodds=grid.free_logodds,
                   glass_threshold=grid.glass_threshold)


def _simulated_scene_name(root) -> str | None:
    """The name in a simulated session's gt/scene.json, or None (a recording has none)."""
    try:
        name = json.loads((Path(root) / "gt" / "scene.json").read_text()).get("name")
    except (OSError, ValueError, AttributeError):
        return None
    return name if isinstance(name, str) else None


def _replayed_session(result: Path):
    """The session a replay output folder was made from, or None."""
    from glassnav.session import Session

    try:
        summary = json.loads((result / "summary.json").read_text())
        return Session.open(summary["session"])
    except (OSError, ValueError, KeyError, TypeError, GlassnavError):
        return None


def add_arguments(parser) -> None:
    parser.add_argument("result", help="a replay output folder (holding map.npz) or a map .npz / nav2 .yaml")
    parser.add_argument("scene", help="the scene file the session was simulated from, or a built-in name")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args) -> int:
    metrics = evaluate_map(args.result, args.scene)
    if args.json:
        print(json.dumps(metrics, indent=2))
        return 0
    for key in ("glass_recall", "opaque_recall", "false_obstacles", "iou", "unknown"):
        print(f"{key:16s} {metrics[key]:.3f}")
    print(f"cells: {metrics['observable_cells']} observable, {metrics['glass_cells']} glass, "
          f"{metrics['opaque_cells']} opaque (observable from the {metrics['poses_from']})")
    print(f"grid config (height band, obstacle range): {metrics['grid_config_from']}")
    return 0
