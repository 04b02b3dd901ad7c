"""Glass-aware 2D log-odds occupancy grid that grows with the explored area.

Cells live in square tiles allocated when first observed, so memory follows the area seen, not a
bounding box. Two layers: depth evidence (``log_odds``) and glass evidence (``glass``). Depth rays
clear the cells they pass, except cells held as glass: a camera that looks through a pane must not
erase it. Glass is released only by radar evidence that the pane is gone (the radar sees past it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from glassnav.config import GridConfig
from glassnav.gridmap import GridMap
from glassnav.scan import Scan


@dataclass(frozen=True)
class RadarBeam:
    """What the radar saw this frame, in the world frame."""

    origin_m: np.ndarray  # (3,)
    boresight: np.ndarray  # (3,) unit
    ranges_m: tuple[float, ...]  # every detected reflector
    min_range_m: float
    max_range_m: float


# Per-cell layers: depth log-odds, glass log-odds, the glass pane's normal (world yaw, radians, known
# up to sign) and whether any update touched the cell.
LAYERS = {"log_odds": np.float32, "glass": np.float32, "glass_normal": np.float32, "observed": bool}


def _blank(shape: tuple[int, int]) -> dict[str, np.ndarray]:
    return {name: np.zeros(shape, dtype) for name, dtype in LAYERS.items()}


class OccupancyGrid:
    """World-anchored grid: cell (row, col) spans x in [col, col + 1) * res and y in [row, row + 1) * res."""

    def __init__(self, config: GridConfig, glass: bool = True):
        self.config, self.glass_enabled = config, glass
        self._tiles: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self._bounds: tuple[int, int, int, int] | None = None  # min row, min col, max row, max col of the tiles

    # ---- per-frame update -------------------------------------------------------------------------
    def integrate(self, scan: Scan, glass_xyz_m: np.ndarray, beam: RadarBeam | None,
                  glass_normal_xy: np.ndarray | None = None, forget_xy_m: np.ndarray | None = None,
                  glass_weight: np.ndarray | None = None) -> None:
        """Apply one frame.

        glass_xyz_m: (K, 3) glass points, world frame. glass_normal_xy: horizontal normal of their
        pane in the world frame, (2,) for all or (K, 2) per point, or None to take each point's
        direction from the sensor. forget_xy_m: (F, 2) points whose cells lose their glass evidence
        (a tracked pane that was released: the door opened). glass_weight: (K,) in (0, 1], the share
        of ``glass_hit`` each point gives its cell (a cell takes its points' largest); None: all 1.
        """
        cfg, res = self.config, self.config.resolution_m
        normals = None if glass_normal_xy is None else np.asarray(glass_normal_xy, dtype=np.float64)
        if self.glass_enabled and len(glass_xyz_m):
            z = glass_xyz_m[:, 2]
            in_band = (z >= cfg.min_height_m) & (z <= cfg.max_height_m)
            glass_xy = glass_xyz_m[in_band, :2]
            weight = None if glass_weight is None else np.asarray(glass_weight, np.float32)[in_band]
            if normals is not None and normals.ndim == 2:
                normals = normals[in_band]
        else:
            glass_xy, weight = np.zeros((0, 2)), None
        forget = np.zeros((0, 2)) if forget_xy_m is None or not self.glass_enabled else np.asarray(forget_xy_m)
        release = self.glass_enabled and beam is not None and len(beam.ranges_m) > 0
        extent = [scan.sensor_xy_m[None], scan.end_xy_m, glass_xy, forget]
        if release:  # every cell the release may lower: the cone of feet, release_lateral_m around it
            extent.append(self._release_reach(beam))
        pts = np.concatenate(extent)
        if len(pts) == 1 and not len(scan.end_xy_m):
            return
        t = cfg.tile_cells
        cells = np.floor(pts / res).astype(np.int64)
        tr0, tc0 = cells[:, 1].min() // t, cells[:, 0].min() // t
        tr1, tc1 = cells[:, 1].max() // t, cells[:, 0].max() // t
        win = _Window(self, tr0, tc0, tr1, tc1)

        if len(glass_xy):
            g = win.index(glass_xy)
            marked = np.zeros(win.shape, bool)
            marked[g[:, 0], g[:, 1]] = True
            if weight is None:
                gain = cfg.glass_hit * marked
            else:
                gain = np.zeros(win.shape, np.float32)
                np.maximum.at(gain, (g[:, 0], g[:, 1]), cfg.glass_hit * weight)
            np.minimum(win.glass + gain, cfg.glass_clamp_max, out=win.glass)
            win.observed |= marked
            if normals is None:
                d = glass_xy - scan.sensor_xy_m
                win.glass_normal[g[:, 0], g[:, 1]] = np.arctan2(d[:, 1], d[:, 0])
            elif normals.ndim == 2:
                win.glass_normal[g[:, 0], g[:, 1]] = np.arctan2(normals[:, 1], normals[:, 0])
            else:
                win.glass_normal[marked] = math.atan2(normals[1], normals[0])
        if len(forget):
            f = win.index(forget)
            win.glass[f[:, 0], f[:, 1]] = 0.0
        if release:
            self._release(win, beam)

        free, hit = self._raytrace(win, scan)
        if self.glass_enabled:
            free &= ~(win.glass > cfg.glass_threshold)
        lo = win.log_odds
        lo += cfg.miss * free + cfg.hit * hit
        np.clip(lo, cfg.clamp_min, cfg.clamp_max, out=lo)
        win.observed |= free | hit
        win.store()

    def _raytrace(self, win: "_Window", scan: Scan) -> tuple[np.ndarray, np.ndarray]:
        res = self.config.resolution_m
        free = np.zeros(win.shape, bool)
        hit = np.zeros(win.shape, bool)
        if not len(scan.end_xy_m):
            return free, hit
        delta = scan.end_xy_m - scan.sensor_xy_m
        length = np.hypot(delta[:, 0], delta[:, 1])
        step = 0.5 * res
        t = (np.arange(int(math.ceil(length.max() / step)) + 1) * step).astype(np.float32)  # (S,)
        # Samples past a ray's end repeat its end, so every index is valid and no mask is needed.
        t = np.minimum(t[None, :], length[:, None].astype(np.float32))  # (R, S)
        unit = (delta / np.maximum(length, 1e-9)[:, None] / res).astype(np.float32)
        start = scan.sensor_xy_m / res
        cols = np.floor(np.float32(start[0] - win.c0) + unit[:, :1] * t).astype(np.int64)
        rows = np.floor(np.float32(start[1] - win.r0) + unit[:, 1:] * t).astype(np.int64)
        # float32 can round a sensor a hair inside the window's edge onto the cell past it.
        np.clip(cols, 0, win.shape[1] - 1, out=cols)
        np.clip(rows, 0, win.shape[0] - 1, out=rows)
        # A ray clears the cells it passes, not the one it ends in (as nav2's and OctoMap's ray casts):
        # a ray without a hit may end on a surface past obstacle_max_range_m, which it must not clear.
        cells = rows * win.shape[1] + cols
        flat = np.zeros(free.size + 1, bool)  # the last slot takes the samples in a ray's own end cell
        flat[np.where(cells != cells[:, -1:], cells, free.size)] = True
        free = flat[:-1].reshape(win.shape)
        ends = win.index(scan.end_xy_m[scan.hit])
        hit[ends[:, 0], ends[:, 1]] = True
        return free & ~hit, hit

    def _release_reach(self, beam: RadarBeam) -> np.ndarray:
        """Points (N, 2) whose bounding box holds every cell ``_release`` may lower: the radar, its
        release cone's edges and axis at max range, each widened by release_lateral_m."""
        cfg = self.config
        axis = beam.boresight[:2] / max(float(np.hypot(*beam.boresight[:2])), 1e-9)
        ends = [beam.origin_m[:2], beam.origin_m[:2] + beam.max_range_m * axis]  # the arc bulges past its chord
        for angle in (-math.radians(cfg.release_cone_deg), math.radians(cfg.release_cone_deg)):
            c, s = math.cos(angle), math.sin(angle)
            ends.append(beam.origin_m[:2] + beam.max_range_m * np.array([c * axis[0] - s * axis[1],
                                                                          s * axis[0] + c * axis[1]]))
        pad = cfg.release_lateral_m
        return np.array([e + (dx, dy) for e in ends for dx in (-pad, pad) for dy in (-pad, pad)])

    def _release(self, win: "_Window", beam: RadarBeam) -> None:
        """Lower the glass evidence of held cells that the radar should see and sees past.

        A smooth pane returns 60 GHz only from its specular point, the foot of the perpendicular from
        the radar. So a cell counts as evidence only when it lies within ``release_lateral_m`` of
        that foot (given its stored normal), the foot is inside the beam and itself held glass, and
        the radar reports a reflector beyond the cell with none at the cell's range: the door opened,
        or the pane is gone.
        """
        cfg = self.config
        rows, cols = np.nonzero(win.glass > 0)
        if not len(rows):
            return
        centre = (np.stack([cols + win.c0, rows + win.r0], axis=1) + 0.5) * cfg.resolution_m
        rel = centre - beam.origin_m[:2]
        phi = win.glass_normal[rows, cols]
        normal = np.stack([np.cos(phi), np.sin(phi)], axis=1)
        along = (rel * normal).sum(axis=1)
        normal *= np.where(along < 0, -1.0, 1.0)[:, None]  # point from the radar to the pane
        along = np.abs(along)
        lateral = np.abs(rel[:, 0] * normal[:, 1] - rel[:, 1] * normal[:, 0])
        axis = beam.boresight[:2] / max(float(np.hypot(*beam.boresight[:2])), 1e-9)
        in_beam = normal @ axis >= math.cos(math.radians(cfg.release_cone_deg))
        gap = np.asarray(beam.ranges_m)[None, :] - along[:, None]  # reflector range minus pane range
        seen_past = (gap > cfg.release_margin_m).any(axis=1) & ~(np.abs(gap) <= cfg.release_margin_m).any(axis=1)
        sel = (seen_past & in_beam & (lateral <= cfg.release_lateral_m)
               & (along >= beam.min_range_m) & (along <= beam.max_range_m))
        # The specular point itself must be held glass: past a pane's edge the radar sees nothing of
        # it, which says nothing about whether it is still there.
        foot = win.index(beam.origin_m[None, :2] + along[sel, None] * normal[sel])
        inside = (foot >= 0).all(axis=1) & (foot[:, 0] < win.shape[0]) & (foot[:, 1] < win.shape[1])
        on_glass = np.zeros(len(foot), bool)
        on_glass[inside] = win.glass[foot[inside, 0], foot[inside, 1]] > cfg.glass_threshold
        sel[np.flatnonzero(sel)[~on_glass]] = False
        g = win.glass
        g[rows[sel], cols[sel]] = np.maximum(g[rows[sel], cols[sel]] - cfg.glass_release, 0.0)

    def map_shape_with(self, xy_m: np.ndarray) -> tuple[int, int]:
        """(rows, cols) of the dense map (``to_map``) once the tiles holding ``xy_m`` (N, 2) are added."""
        t, res = self.config.tile_cells, self.config.resolution_m
        keys = np.floor(np.asarray(xy_m, np.float64).reshape(-1, 2) / (res * t)).astype(np.int64)[:, ::-1]
        if self._bounds is not None:
            keys = np.concatenate([keys, np.array(self._bounds, np.int64).reshape(2, 2)])
        if not len(keys):
            return (0, 0)
        span = keys.max(axis=0) - keys.min(axis=0) + 1
        return int(span[0] * t), int(span[1] * t)

    # ---- checkpoints -----------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """Every tile as arrays: ``keys`` (K, 2) tile (row, col), one (K, t, t) array per layer."""
        keys = sorted(self._tiles)
        t = self.config.tile_cells
        out = {"keys": np.array(keys, np.int64).reshape(-1, 2)}
        for name, dtype in LAYERS.items():
            out[name] = np.stack([self._tiles[k][name] for k in keys]) if keys else np.zeros((0, t, t), dtype)
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Replace the grid's tiles with those of :meth:`state`."""
        t = self.config.tile_cells
        keys = np.asarray(state["keys"], np.int64).reshape(-1, 2)
        for name, dtype in LAYERS.items():
            if state[name].shape != (len(keys), t, t) or state[name].dtype != dtype:
                raise ValueError(f"grid layer {name}: expected {(len(keys), t, t)} {np.dtype(dtype)}, "
                                 f"got {state[name].shape} {state[name].dtype}")
        self._tiles = {(int(r), int(c)): {name: np.array(state[name][i]) for name in LAYERS}
                       for i, (r, c) in enumerate(keys)}
        self._bounds = None
        for key in self._tiles:
            self._extend_bounds(key)

    def _extend_bounds(self, key: tuple[int, int]) -> None:
        r, c = key
        b = self._bounds
        self._bounds = (r, c, r, c) if b is None else (min(b[0], r), min(b[1], c), max(b[2], r), max(b[3], c))

    # ---- reading ---------------------------------------------------------------------------------
    @property
    def tile_count(self) -> int:
        return len(self._tiles)

    def memory_bytes(self) -> int:
        return self.tile_count * self.config.tile_cells ** 2 * sum(np.dtype(d).itemsize for d in LAYERS.values())

    def to_map(self) -> GridMap:
        """Dense copy of every allocated tile; cells outside them are unknown."""
        cfg = self.config
        if not self._tiles:
            keys = np.zeros((1, 2), np.int64)
        else:
            keys = np.array(list(self._tiles), dtype=np.int64)
        tr0, tc0 = keys.min(axis=0)
        tr1, tc1 = keys.max(axis=0)
        win = _Window(self, int(tr0), int(tc0), int(tr1), int(tc1))
        return GridMap(log_odds=win.log_odds, glass=win.glass, observed=win.observed,
                       origin_xy_m=(float(win.c0 * cfg.resolution_m), float(win.r0 * cfg.resolution_m)),
                       resolution_m=cfg.resolution_m, occupied_logodds=cfg.occupied_logodds,
                       free_logodds=cfg.free_logodds, glass_threshold=cfg.glass_threshold)


class _Window:
    """A dense block of tiles copied out of the grid; ``store`` writes the observed ones back."""

    def __init__(self, grid: OccupancyGrid, tr0: int, tc0: int, tr1: int, tc1: int):
        t = grid.config.tile_cells
        self.grid, self.tr0, self.tc0, self.t = grid, tr0, tc0, t
        self.r0, self.c0 = tr0 * t, tc0 * t
        self.shape = ((tr1 - tr0 + 1) * t, (tc1 - tc0 + 1) * t)
        self.layers = _blank(self.shape)
        # Look up the window's own tiles (not every tile of the map): the cost follows the frame's extent.
        for tr in range(tr0, tr1 + 1):
            for tc in range(tc0, tc1 + 1):
                tile = grid._tiles.get((tr, tc))
                if tile is not None:
                    sl = self._slice(tr, tc)
                    for name, layer in self.layers.items():
                        layer[sl] = tile[name]
        self.log_odds, self.glass = self.layers["log_odds"], self.layers["glass"]
        self.glass_normal, self.observed = self.layers["glass_normal"], self.layers["observed"]

    def _slice(self, tr: int, tc: int) -> tuple[slice, slice]:
        r, c = (tr - self.tr0) * self.t, (tc - self.tc0) * self.t
        return slice(r, r + self.t), slice(c, c + self.t)

    def index(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) world x, y -> (N, 2) window (row, col)."""
        cells = np.floor(xy_m / self.grid.config.resolution_m).astype(np.int64)
        return np.stack([cells[:, 1] - self.r0, cells[:, 0] - self.c0], axis=1)

    def store(self) -> None:
        t, tiles = self.t, self.grid._tiles
        nr, nc = self.shape[0] // t, self.shape[1] // t
        seen = self.observed.reshape(nr, t, nc, t).any(axis=(1, 3))
        for i, j in zip(*np.nonzero(seen)):
            key = (self.tr0 + int(i), self.tc0 + int(j))
            if key not in tiles:
                tiles[key] = _blank((t, t))
                self.grid._extend_bounds(key)
            tile = tiles[key]
            sl = self._slice(*key)
            for name, layer in self.layers.items():
                tile[name][:] = layer[sl]
