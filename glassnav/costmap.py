"""nav2 costmap values from a finished grid: inflation as costmap_2d's InflationLayer computes it.

Costs follow ``nav2_costmap_2d``: 0 free, 1..252 graded, 253 inscribed (the robot centre here means
collision), 254 lethal, 255 unknown. Arrays keep the grid's layout: row 0 is the lowest world y.
"""

from __future__ import annotations

import math

import numpy as np

from glassnav.config import CostmapConfig
from glassnav.errors import InputError
from glassnav.gridmap import GridMap

FREE_COST = 0
INSCRIBED_COST = 253
LETHAL_COST = 254
UNKNOWN_COST = 255

# A distance this close above the inflation radius still counts as inside it: k cells * resolution
# lands a rounding error above a radius that is an exact multiple of the resolution.
_RADIUS_SLACK_M = 1e-9


def inflation_cost(distance_m: np.ndarray, config: CostmapConfig) -> np.ndarray:
    """Cost of cells ``distance_m`` metres from the nearest lethal cell; uint8, same shape.

    254 at 0, 253 for ``0 < d <= inscribed_radius_m``, ``floor(252 * exp(-cost_scaling_factor *
    (d - inscribed_radius_m)))`` out to ``inflation_radius_m``, 0 beyond (and for ``inf``).
    The arithmetic (double precision, truncation) is the InflationLayer's ``computeCost``.
    """
    config.validate()
    d = np.asarray(distance_m, dtype=np.float64)
    if np.isnan(d).any() or (d < 0).any():
        raise InputError("distance_m must be non-negative numbers (inf allowed), got NaN or < 0")
    r_in = float(config.inscribed_radius_m)
    cost = np.zeros(d.shape, dtype=np.uint8)
    graded = (d > r_in) & (d <= config.inflation_radius_m + _RADIUS_SLACK_M)
    factor = np.exp(-config.cost_scaling_factor * (d[graded] - r_in))
    cost[graded] = np.floor((INSCRIBED_COST - 1) * factor).astype(np.uint8)
    cost[(d > 0) & (d <= r_in)] = INSCRIBED_COST
    cost[d == 0] = LETHAL_COST
    return cost


def costmap_from_grid(grid: GridMap, config: CostmapConfig) -> np.ndarray:
    """(H, W) uint8 costmap of ``grid``, as nav2's static + inflation layers would build it.

    Lethal cells are ``grid.occupied_mask()`` (depth obstacles and held glass). Other cells take
    :func:`inflation_cost` of the Euclidean distance between cell centres to the nearest lethal
    cell. Cells unknown in ``grid.occupancy()`` stay 255 unless, as in the InflationLayer, the
    inflated cost is >= 253 (or > 0 with ``config.inflate_unknown``).

    Differs from nav2 only in the outer edge: nav2 inflates out to ``ceil(inflation_radius /
    resolution)`` cells, this stops at the radius itself (the same when the radius is a multiple
    of the resolution). nav2 also grows the distance field by a wavefront, which can overestimate
    the exact nearest-cell distance used here by a fraction of a cell.
    """
    config.validate()
    lethal = np.asarray(grid.occupied_mask(), dtype=bool)
    if lethal.ndim != 2:
        raise InputError(f"grid arrays must be 2D, got shape {lethal.shape}")
    resolution_m = float(grid.resolution_m)
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise InputError(f"grid.resolution_m must be a positive number, got {grid.resolution_m!r}")
    distance_m = lethal_distance_m(lethal, resolution_m, config.inflation_radius_m)
    cost = inflation_cost(distance_m, config)
    unknown = np.asarray(grid.occupancy()) == -1
    keeps_cost = cost > FREE_COST if config.inflate_unknown else cost >= INSCRIBED_COST
    cost[unknown & ~keeps_cost] = UNKNOWN_COST
    return cost


def costmap_to_occupancy_values(cost: np.ndarray) -> np.ndarray:
    """uint8 costs -> int8 values as nav2's Costmap2DPublisher puts them in an OccupancyGrid.

    0 -> 0, 1..252 -> ``1 + (97 * (i - 1)) // 251`` (1..98, integer division as nav2's table),
    253 -> 99, 254 -> 100, 255 -> -1.
    """
    cost = np.asarray(cost)
    if cost.dtype.kind not in "ui":
        raise InputError(f"cost must be an integer array, got dtype {cost.dtype}")
    if cost.size and (cost.min() < 0 or cost.max() > 255):
        raise InputError("cost values must lie in 0..255")
    return _OCCUPANCY_OF_COST[cost.astype(np.intp)]


def _occupancy_table() -> np.ndarray:
    i = np.arange(256)
    table = (1 + (97 * (i - 1)) // 251).astype(np.int8)
    table[FREE_COST] = 0
    table[INSCRIBED_COST] = 99
    table[LETHAL_COST] = 100
    table[UNKNOWN_COST] = -1
    return table


_OCCUPANCY_OF_COST = _occupancy_table()


def lethal_distance_m(lethal: np.ndarray, resolution_m: float, max_m: float) -> np.ndarray:
    """(H, W) float64 distance between cell centres to the nearest ``lethal`` cell, in metres.

    Exact for every distance up to ``max_m``; beyond that a cell may read ``inf`` (no lethal cell
    near enough to matter). All ``inf`` when nothing is lethal.
    """
    lethal = np.asarray(lethal, dtype=bool)
    if not lethal.any():
        return np.full(lethal.shape, np.inf)
    try:
        import cv2
    except ImportError:
        cells = _distance_cells_windowed(lethal, max_m / resolution_m)
    else:
        cells = _distance_cells_cv2(lethal, cv2)
    return cells * resolution_m


def _distance_cells_cv2(lethal: np.ndarray, cv2) -> np.ndarray:
    free = np.ascontiguousarray(~lethal, dtype=np.uint8)
    d32 = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # The squared distance between cell centres is an integer; recover it from float32 so the
    # distance is the double-precision sqrt nav2's distance cache uses (exact below ~2000 cells).
    squared = np.rint(d32.astype(np.float64) ** 2)
    return np.sqrt(squared)


def _distance_cells_windowed(lethal: np.ndarray, max_cells: float) -> np.ndarray:
    """numpy fallback: scan every offset within ``max_cells``, nearest offsets first."""
    reach = int(math.floor(max_cells + 1e-9)) + 1
    h, w = lethal.shape
    padded = np.zeros((h + 2 * reach, w + 2 * reach), dtype=bool)
    padded[reach:reach + h, reach:reach + w] = lethal
    squared = np.full(lethal.shape, np.inf)
    offsets = [(di * di + dj * dj, di, dj) for di in range(-reach, reach + 1)
               for dj in range(-reach, reach + 1) if di * di + dj * dj <= reach * reach]
    for n, di, dj in sorted(offsets):
        hit = padded[reach + di:reach + di + h, reach + dj:reach + dj + w]
        np.minimum(squared, np.where(hit, float(n), np.inf), out=squared)
    return np.sqrt(squared)
