"""Ground-truth occupancy of a scene at a map resolution: every wall, pane and box rasterised."""

from __future__ import annotations

import math

import cv2
import numpy as np

from glassnav.config import GridConfig
from glassnav.geometry import segment_points
from glassnav.gridmap import GridMap
from glassnav.sim.scene import Scene


def _segment_cells(a, b, res: float, origin: np.ndarray) -> np.ndarray:
    """(N, 2) unique (row, col) of the cells the segment a -> b passes through (points sampled at
    res / 4: boxes' outlines, whose inside is filled anyway)."""
    cells = np.floor((segment_points(a, b, res / 4) - origin) / res).astype(np.int64)
    return np.unique(cells[:, ::-1], axis=0)


def _crossed_cells(a, b, res: float, origin: np.ndarray) -> np.ndarray:
    """(N, 2) (row, col) of every cell the segment a -> b crosses, in order, one axis step at a time
    (Amanatides and Woo), so the line is 4-connected: no diagonal gap an 8-connected planner could
    slip through, which sampling points along it leaves where it clips a cell's corner."""
    p = (np.asarray(a, np.float64) - origin) / res
    q = (np.asarray(b, np.float64) - origin) / res
    cell, end = np.floor(p).astype(np.int64), np.floor(q).astype(np.int64)
    d = q - p
    step = np.sign(d).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_delta = np.where(step != 0, 1.0 / np.abs(d), np.inf)
        t_max = np.where(step > 0, (cell + 1 - p) / d, np.where(step < 0, (cell - p) / d, np.inf))
    out = [tuple(cell)]
    for _ in range(int(np.abs(end - cell).sum())):
        axis = int(np.argmin(t_max))
        cell[axis] += step[axis]
        t_max[axis] += t_delta[axis]
        out.append(tuple(cell))
    return np.array(out, np.int64)[:, ::-1]


def ground_truth_map(scene: Scene, grid: GridConfig | None = None, margin_m: float = 1.0) -> GridMap:
    """A GridMap of the scene: obstacles occupied, glass (and mirrors) also in the glass layer, free
    elsewhere, the scene's bounds and ``margin_m`` around them. Only what stands inside the grid's
    height band counts. A glass cell is one whose only obstacle in the band is a pane: where a wall,
    a box, a window's sill or lintel, a frame's bar or post stands in the band in the same cell,
    depth sees an opaque obstacle there, and the cell is opaque."""
    grid = grid or GridConfig()
    res = grid.resolution_m
    x0, y0, x1, y1 = scene.bounds_xy()
    origin = np.array([math.floor((x0 - margin_m) / res) * res, math.floor((y0 - margin_m) / res) * res])
    w = int(math.ceil((x1 + margin_m - origin[0]) / res))
    h = int(math.ceil((y1 + margin_m - origin[1]) / res))
    opaque = np.zeros((h, w), bool)  # cells with something in the band that depth sees
    panes = np.zeros((h, w), bool)
    band = (grid.min_height_m, grid.max_height_m)

    def overlaps(bottom: float, top: float) -> bool:
        return bottom < top and bottom <= band[1] and top >= band[0]

    def mark(layer: np.ndarray, a, b) -> None:
        rc = _crossed_cells(a, b, res, origin)
        layer[rc[:, 0], rc[:, 1]] = True

    for wall in scene.walls:
        if overlaps(0.0, wall.height_m):
            mark(opaque, wall.start, wall.end)
    for pane in scene.glass:
        f = pane.frame_m
        low = pane.bottom_m + f if pane.bottom_m > 0 else 0.0  # no bottom bar on the floor
        if overlaps(low, pane.top_m - f):
            mark(panes, pane.start, pane.end)
        # Its opaque parts: the frame's bars (posts full height), a window's sill and lintel.
        bars = [(pane.top_m - f, pane.top_m)] + ([(pane.bottom_m, low)] if pane.bottom_m > 0 else [])
        if pane.kind == "window":
            bars += [(0.0, pane.bottom_m), (pane.top_m, scene.ceiling_m)]
        if any(overlaps(*bar) for bar in bars):  # a bar of no height (frame_m 0, no sill) is none
            mark(opaque, pane.start, pane.end)
        if f > 0 and overlaps(pane.bottom_m, pane.top_m):
            along = (np.asarray(pane.end, float) - pane.start) / math.dist(pane.start, pane.end)
            post = along * (f - 1e-6)  # a post ending on a cell boundary stays out of the next cell
            mark(opaque, pane.start, pane.start + post)
            mark(opaque, pane.end - post, pane.end)
    for box in scene.boxes:
        if overlaps(0.0, box.size[2]):
            c, s = math.cos(math.radians(box.yaw_deg)), math.sin(math.radians(box.yaw_deg))
            half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.array(box.size[:2]) / 2
            corners = half @ np.array([[c, s], [-s, c]]) + np.array(box.center)
            pix = (corners - origin) / res  # x -> col, y -> row
            filled = np.zeros((h, w), np.uint8)
            cv2.fillPoly(filled, [np.round(pix - 0.5).astype(np.int32)], 1)
            opaque |= filled.astype(bool)
            for a, b in zip(corners, np.roll(corners, -1, axis=0)):
                rc = _segment_cells(a, b, res, origin)
                opaque[rc[:, 0], rc[:, 1]] = True
    occupied = opaque | panes
    glass = panes & ~opaque
    log_odds = np.where(occupied, grid.clamp_max, grid.clamp_min).astype(np.float32)
    return GridMap(log_odds=log_odds, glass=np.where(glass, grid.glass_clamp_max, 0.0).astype(np.float32),
                   observed=np.ones((h, w), bool), origin_xy_m=(float(origin[0]), float(origin[1])),
                   resolution_m=res, occupied_logodds=grid.occupied_logodds, free_logodds=grid.free_logodds,
                   glass_threshold=grid.glass_threshold)
