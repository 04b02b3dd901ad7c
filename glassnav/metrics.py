"""Map quality against a scene's ground truth (a GridMap from ``glassnav.sim.ground_truth``)."""

from __future__ import annotations

import math

import numpy as np

from glassnav.errors import InputError
from glassnav.gridmap import GridMap


def lookup(truth: GridMap, mask: np.ndarray, grid: GridMap) -> tuple[np.ndarray, np.ndarray]:
    """Cells of ``grid`` at the centres of ``truth``'s cells in ``mask``; and which fall inside it."""
    rows, cols = np.nonzero(mask)
    rc = grid.cell_of(truth.center_of(rows, cols))
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < grid.shape[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < grid.shape[1])
    return rc, inside


def check_resolution(truth: GridMap, grid: GridMap) -> None:
    """The tolerances are in cells: ``grid`` must have the truth's resolution."""
    if not math.isclose(grid.resolution_m, truth.resolution_m, rel_tol=1e-6):
        raise InputError(f"map: expected the ground truth's resolution {truth.resolution_m} m, got "
                         f"{grid.resolution_m} m (the one-cell tolerance is in cells)")


def glass_recall(truth: GridMap, grid: GridMap, tolerance_cells: int = 1) -> tuple[float, float, int]:
    """Share of ground-truth glass cells that ``grid`` holds occupied within ``tolerance_cells``.

    Returns (over all glass cells, over those ``grid`` observed, number of glass cells); the shares
    are NaN where there is nothing to count (no glass, or none observed). A pane on a cell boundary
    may be marked on either side, hence the tolerance.
    """
    check_resolution(truth, grid)
    rc, inside = lookup(truth, truth.glass_mask(), grid)
    held = np.zeros(len(rc), bool)
    seen = np.zeros(len(rc), bool)
    held[inside] = grid.occupied_near(rc[inside, 0], rc[inside, 1], tolerance_cells)
    seen[inside] = grid.observed[rc[inside, 0], rc[inside, 1]]
    return (float(held.mean()) if len(held) else math.nan, float(held[seen].mean()) if seen.any() else math.nan, len(rc))


def glass_free_share(truth: GridMap, grid: GridMap, tolerance_cells: int = 0) -> float:
    """Share of ground-truth glass cells that ``grid`` calls free with no occupied cell within
    ``tolerance_cells``: what a planner would drive through. With a tolerance, a pane held in the
    cell beside a cell boundary it lies on (its other side is free space) is no gap. NaN without glass."""
    check_resolution(truth, grid)
    rc, inside = lookup(truth, truth.glass_mask(), grid)
    free = np.zeros(len(rc), bool)
    free[inside] = grid.occupancy()[rc[inside, 0], rc[inside, 1]] == 0
    if tolerance_cells:
        free[inside] &= ~grid.occupied_near(rc[inside, 0], rc[inside, 1], tolerance_cells)
    return float(free.mean()) if len(free) else math.nan


def false_obstacle_share(truth: GridMap, grid: GridMap, tolerance_cells: int = 1) -> float:
    """Occupied cells of ``grid`` farther than ``tolerance_cells`` from every ground-truth obstacle,
    over the cells ``grid`` observed that are free in the ground truth and as far from every obstacle."""
    import cv2

    check_resolution(truth, grid)
    rows, cols = np.nonzero(grid.observed)
    rc = truth.cell_of(grid.center_of(rows, cols))
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < truth.shape[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < truth.shape[1])
    k = 2 * tolerance_cells + 1
    near = cv2.dilate(truth.occupied_mask().astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    truth_free = np.zeros(len(rc), bool)
    truth_near = np.ones(len(rc), bool)  # outside the truth's extent: no verdict
    truth_free[inside] = truth.free_mask()[rc[inside, 0], rc[inside, 1]]
    truth_near[inside] = near[rc[inside, 0], rc[inside, 1]]
    occupied = grid.occupied_mask()[rows, cols]
    free_cells = truth_free & ~truth_near
    return float((occupied & free_cells).sum() / max(1, free_cells.sum()))
