"""Glass-aware 3D log-odds voxel map that grows with the explored volume.

The 3D sibling of :mod:`glassnav.grid`. Voxels live in cubic blocks of ``block_voxels`` per side,
allocated the first time a frame touches them and found through a dict keyed by block index, so
memory follows the volume seen, never a fixed box. Each voxel holds float32 depth log-odds, float32
glass evidence and an observed flag. Depth rays clear the voxels they pass, except voxels held as
glass: a depth camera looks through a pane, and must not erase it.

Frames and units: every point is in the world frame, in metres. Voxel ``(i, j, k)`` spans
``[i, i + 1) * resolution_m`` in x (likewise y, z); its centre is ``(i + 0.5) * resolution_m``.

Approximations, chosen to keep a 640 x 480 frame (307k points) cheap:

* Rays are cast to one representative point per distinct endpoint voxel (the other points in that
  voxel share its ray). Marking is exact: every endpoint voxel gets its hit. Clearing is close:
  rays from points in the same endpoint voxel differ by under one voxel at the far end and coincide
  near the sensor; a voxel cut only by the dropped rays near a grazing surface may miss its miss.
  Rays longer than ``max_range_m`` are truncated there and deduplicated by their truncated end.
* Towards the sensor rays are thinned: the part of a ray within [1/2^(L+1), 1/2^L] of its length is
  cast only for one ray per endpoint cell of a lattice 2^L voxels coarse (L = 0..3), so rays there lie
  no farther apart than at their ends, where every endpoint voxel has its ray. Near the sensor every
  voxel is crossed by many rays; the thinning drops the repeats.
* Rays are sampled once per voxel length, not walked voxel by voxel as OctoMap's 3D DDA does, so a
  voxel that a ray crosses near its corner or edge can be skipped by that ray; rays lie at most a
  voxel apart (above), so its neighbours' rays cross it instead.
* As OctoMap's ``insertPointCloud``, a voxel gets at most one miss and one hit per frame, and a voxel
  hit this frame gets no miss.
"""

from __future__ import annotations

import math
import os
import secrets
from pathlib import Path

import numpy as np

from glassnav.config import VoxelConfig
from glassnav.errors import GlassnavError, InputError
from glassnav.inputs import is_finite_number


_RAY_LEVELS = 4  # ray thinning levels towards the sensor (integrate)

# Bytes per voxel: log-odds (float32), glass (float32), observed (bool).
_VOXEL_BYTES = 4 + 4 + 1
_GLASS_RGB = np.array([0, 0, 255], np.uint8)
_OTHER_RGB = np.array([128, 128, 128], np.uint8)


class VoxelMap:
    """Sparse block-hashed voxel map; ``integrate`` is the only verb that changes depth evidence."""

    def __init__(self, config: VoxelConfig | None = None):
        self.config = config or VoxelConfig()
        self.config.validate()
        b3 = self.config.block_voxels ** 3
        self._slots: dict[tuple[int, int, int], int] = {}  # block index -> row in the pools
        self._keys = np.zeros((0, 3), np.int64)  # (capacity, 3) block index of each row
        self._log_odds = np.zeros((0, b3), np.float32)
        self._glass = np.zeros((0, b3), np.float32)
        self._observed = np.zeros((0, b3), bool)

    # ---- per-frame update -------------------------------------------------------------------------
    def integrate(self, points_world: np.ndarray, origin_m: np.ndarray,
                  glass_points_world: np.ndarray | None = None, glass_weights: np.ndarray | None = None) -> None:
        """Apply one frame.

        points_world: (N, 3) depth points, world frame, metres (non-finite rows are dropped).
        origin_m: (3,) sensor origin, world frame. glass_points_world: (K, 3) points the glass detector
        marked, world frame; those farther than ``max_range_m`` from the origin are ignored.
        glass_weights: (K,) share of ``glass_hit`` each point gives its voxel, in (0, 1] (None: all 1),
        as in the 2D grid: a point on a guessed plane gives less, so that two frames must agree; a
        voxel takes the largest weight of its points.
        """
        cfg, res = self.config, self.config.resolution_m
        pts = _points(points_world, "points_world")
        origin = np.asarray(origin_m, np.float64).reshape(-1)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise InputError(f"origin_m must be 3 finite numbers, got {origin_m!r}")
        glass = np.asarray(glass_points_world if glass_points_world is not None else np.zeros((0, 3)), np.float64)
        if glass.ndim != 2 or glass.shape[1] != 3:
            raise InputError(f"glass_points_world must have shape (N, 3), got {glass.shape}")
        weights = _glass_weights(glass_weights, len(glass))
        with np.errstate(invalid="ignore"):  # non-finite rows are dropped
            near = np.isfinite(glass).all(axis=1) & (_sq_dist(glass, origin) <= cfg.max_range_m ** 2)
        glass, weights = glass[near], weights[near]

        r2 = _sq_dist(pts, origin)
        valid = r2 > 1e-12  # a point at the sensor is no measurement
        is_hit = valid & (r2 <= cfg.max_range_m ** 2)
        hits = pts if is_hit.all() else pts[is_hit]
        far = pts[valid & ~is_hit]
        far = origin + (far - origin) * (cfg.max_range_m / np.sqrt(_sq_dist(far, origin)))[:, None]
        if not len(pts) and not len(glass):
            return

        # Everything this frame touches lies in the box of the origin, the ray ends and the glass points.
        parts = [a for a in (origin[None], hits, far, glass) if len(a)]
        win = _Window(np.min([a.min(axis=0) for a in parts], axis=0),
                      np.max([a.max(axis=0) for a in parts], axis=0), res, cfg.block_voxels)
        hit_lin = win.linear(hits)
        # One ray per distinct endpoint voxel, hits and truncated rays apart (module docstring).
        rays = np.concatenate([hits[win.first_per_voxel(hit_lin)],
                               far[win.first_per_voxel(win.linear(far))]])
        if len(rays) > cfg.max_rays:
            rays = rays[:: math.ceil(len(rays) / cfg.max_rays)]

        # One byte per window voxel: 1 a ray crossed it, 2 a depth point ended in it, 4 marked glass.
        flags = np.zeros(-(-win.size // 8) * 8, np.uint8)
        # Near the sensor rays crowd together: the part of each ray in [2^-(L+1), 2^-L] of its length is
        # cast for one ray per distinct endpoint on a lattice 2^L voxels coarse, which keeps the rays'
        # spacing there no wider than at their ends (module docstring).
        segments = []
        for level in range(_RAY_LEVELS):
            t0 = 0.0 if level == _RAY_LEVELS - 1 else 0.5 ** (level + 1)
            segments.append((rays, np.full(len(rays), t0, np.float32), np.full(len(rays), 0.5 ** level, np.float32)))
            if level < _RAY_LEVELS - 1:
                rays = rays[win.first_per_voxel(win.linear(rays, 2 ** (level + 1)), 2 ** (level + 1))]
        ends, t0, t1 = (np.concatenate(parts) for parts in zip(*segments))
        flags[win.ray_voxels(origin, ends, 1.0, t0, t1)] = 1
        flags[hit_lin] = 2  # a voxel hit this frame gets no miss
        if len(glass):
            g_lin = win.linear(glass)
            flags[g_lin] |= 4
            order = np.argsort(g_lin, kind="stable")
            g_lin, starts = np.unique(g_lin[order], return_index=True)
            g_weight = np.maximum.reduceat(weights[order], starts)  # the largest weight in each voxel

        lin = _flatnonzero_sparse(flags)
        f = flags[lin]
        slot, local = self._locate(win, lin)
        flat = slot * cfg.block_voxels ** 3 + local  # into the pools, raveled
        glass_pool, log_odds_pool = self._glass.reshape(-1), self._log_odds.reshape(-1)
        g = glass_pool[flat]
        marked = (f & 4) > 0
        if len(glass):
            w = g_weight[np.searchsorted(g_lin, lin[marked])]
            g[marked] = np.minimum(g[marked] + np.float32(cfg.glass_hit) * w, cfg.glass_clamp_max)
            glass_pool[flat[marked]] = g[marked]
        # 0 nothing, 1 miss, 2 hit; a see-through ray never clears held glass.
        code = (f & 3).astype(np.intp)
        code[(code == 1) & (g > cfg.glass_threshold)] = 0
        lo = log_odds_pool[flat]
        lo += np.array([0.0, cfg.miss, cfg.hit, cfg.hit], np.float32)[code]
        np.clip(lo, cfg.clamp_min, cfg.clamp_max, out=lo)
        log_odds_pool[flat] = lo
        self._observed.reshape(-1)[flat] = True

    def release(self, points_world: np.ndarray, amount: float | None = None) -> int:
        """Lower the glass evidence of the voxels holding ``points_world`` ((N, 3), world frame) by
        ``amount`` (log-odds, default ``glass_release``), floored at 0: the hook for radar evidence that
        a pane is gone. Only allocated voxels change. Returns how many voxels were lowered."""
        pts = _points(points_world, "points_world")
        if amount is None:
            amount = self.config.glass_release
        elif not (is_finite_number(amount) and amount >= 0):
            raise InputError(f"amount: expected a finite log-odds decrement >= 0 (or None), got {amount!r}")
        amount = float(amount)
        if not len(pts) or not self._slots:
            return 0
        vox = np.unique(np.floor(pts / self.config.resolution_m).astype(np.int64), axis=0)
        b = self.config.block_voxels
        slots = np.array([self._slots.get(tuple(k), -1) for k in (vox // b).tolist()], np.int64)
        vox, slots = vox[slots >= 0], slots[slots >= 0]
        local = _local(vox % b, b)
        held = self._glass[slots, local] > 0
        self._glass[slots[held], local[held]] = np.maximum(self._glass[slots[held], local[held]] - amount, 0.0)
        return int(held.sum())

    def _locate(self, win: "_Window", lin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Window voxel indices -> (pool row, index in block), allocating the blocks they fall in."""
        b = self.config.block_voxels
        nx, ny, nz = win.shape
        rest, k = np.divmod(lin.astype(np.int32), np.int32(nz))
        i, j = np.divmod(rest, ny)
        bi, li = np.divmod(i, b)
        bj, lj = np.divmod(j, b)
        bk, lk = np.divmod(k, b)
        _, nby, nbz = win.blocks
        blk_lin = (bi * nby + bj) * nbz + bk
        present = np.flatnonzero(np.bincount(blk_lin, minlength=int(np.prod(win.blocks))))
        lut = np.full(int(np.prod(win.blocks)), -1, np.int64)
        keys = np.stack(np.unravel_index(present, win.blocks), axis=1) + win.lo // b
        lut[present] = [self._slot(tuple(k)) for k in keys.tolist()]
        return lut[blk_lin], (li * b + lj) * b + lk

    def _slot(self, key: tuple[int, int, int]) -> int:
        slot = self._slots.get(key)
        if slot is None:
            slot = len(self._slots)
            if slot == len(self._keys):  # grow the pools by doubling
                cap = max(8, 2 * slot)
                self._keys = _grow(self._keys, cap)
                self._log_odds, self._glass = _grow(self._log_odds, cap), _grow(self._glass, cap)
                self._observed = _grow(self._observed, cap)
            self._keys[slot] = key
            self._slots[key] = slot
        return slot

    # ---- checkpoints -----------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """The allocated blocks as arrays: ``keys`` (n, 3) block index, one (n, b^3) array per layer."""
        n = self.block_count
        return {"keys": self._keys[:n].copy(), "log_odds": self._log_odds[:n].copy(),
                "glass": self._glass[:n].copy(), "observed": self._observed[:n].copy()}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Replace the map's blocks with those of :meth:`state`."""
        keys = np.asarray(state["keys"], np.int64).reshape(-1, 3)
        b3 = self.config.block_voxels ** 3
        for name, dtype in (("log_odds", np.float32), ("glass", np.float32), ("observed", bool)):
            if state[name].shape != (len(keys), b3) or state[name].dtype != dtype:
                raise ValueError(f"voxel layer {name}: expected {(len(keys), b3)} {np.dtype(dtype)}, "
                                 f"got {state[name].shape} {state[name].dtype}")
        self._keys = keys.copy()
        self._log_odds, self._glass = np.array(state["log_odds"]), np.array(state["glass"])
        self._observed = np.array(state["observed"])
        self._slots = {tuple(int(v) for v in k): i for i, k in enumerate(keys)}

    # ---- reading ---------------------------------------------------------------------------------
    @property
    def block_count(self) -> int:
        return len(self._slots)

    def memory_bytes(self) -> int:
        """Bytes held by the voxel pools, spare capacity included (pools grow by doubling)."""
        return self._log_odds.nbytes + self._glass.nbytes + self._observed.nbytes + self._keys.nbytes

    def query(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Layers at the voxels holding ``points_world`` ((N, 3), world frame, metres): depth log-odds
        (N,) float32, glass evidence (N,) float32 and observed (N,) bool; zeros where unallocated."""
        pts = np.asarray(points_world, np.float64).reshape(-1, 3)
        b = self.config.block_voxels
        vox = np.floor(pts / self.config.resolution_m).astype(np.int64)
        slots = np.array([self._slots.get(tuple(k), -1) for k in (vox // b).tolist()], np.int64)
        local = _local(vox % b, b)
        ok = slots >= 0
        out = (np.zeros(len(pts), np.float32), np.zeros(len(pts), np.float32), np.zeros(len(pts), bool))
        for dst, pool in zip(out, (self._log_odds, self._glass, self._observed)):
            dst[ok] = pool[slots[ok], local[ok]]
        return out

    def occupied(self) -> tuple[np.ndarray, np.ndarray]:
        """Voxels that are obstacles: depth log-odds above ``occupied_thresh``, or held as glass (depth
        rarely hits a pane). Returns centres (M, 3) world frame, metres, and is_glass (M,) bool."""
        cfg, n = self.config, self.block_count
        glass = self._glass[:n] > cfg.glass_threshold
        occ = (self._log_odds[:n] > cfg.occupied_logodds) | glass
        return self._centres(occ), glass[occ]

    def _centres(self, mask: np.ndarray) -> np.ndarray:
        b = self.config.block_voxels
        rows, local = np.nonzero(mask)
        ijk = np.stack(np.unravel_index(local, (b, b, b)), axis=1)
        return (self._keys[rows] * b + ijk + 0.5) * self.config.resolution_m

    def to_open3d(self):
        """Occupied voxels as an ``open3d.geometry.VoxelGrid`` (voxel_size = resolution_m, glass blue,
        others grey). The grid's origin is the minimum corner of the occupied voxels."""
        import open3d as o3d

        centres, is_glass = self.occupied()
        res = self.config.resolution_m
        if not len(centres):
            grid = o3d.geometry.VoxelGrid()
            grid.voxel_size = res
            return grid
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
        pcd.colors = o3d.utility.Vector3dVector(_colours(is_glass) / 255.0)
        return o3d.geometry.VoxelGrid.create_from_point_cloud_within_bounds(
            pcd, res, centres.min(axis=0) - 0.5 * res, centres.max(axis=0) + 0.5 * res)

    def export_ply(self, path) -> Path:
        """Write the occupied voxel centres to ``path`` (.ply) atomically: positions (float64, metres,
        world frame), colours (uint8; glass blue, others grey), and per-point scalars ``glass`` (uint8
        0/1) and ``log_odds`` (float32), which open3d's tensor API writes as extra PLY properties."""
        import open3d as o3d

        centres, is_glass = self.occupied()
        if not len(centres):  # open3d writes no PLY of no points; an empty map is still a valid file
            return _atomic(Path(path), lambda tmp: tmp.write_text(_EMPTY_PLY))
        n, cfg = self.block_count, self.config
        occ = (self._log_odds[:n] > cfg.occupied_logodds) | (self._glass[:n] > cfg.glass_threshold)
        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(centres))
        cloud.point.colors = o3d.core.Tensor(_colours(is_glass))
        cloud.point.glass = o3d.core.Tensor(is_glass.astype(np.uint8)[:, None])
        cloud.point.log_odds = o3d.core.Tensor(self._log_odds[:n][occ][:, None])
        return _atomic(Path(path), lambda tmp: o3d.t.io.write_point_cloud(str(tmp), cloud))

    def export_octomap(self, path) -> Path | None:
        """Write an OctoMap binary tree (.bt) atomically, or return None when pyoctomap is missing.

        .bt keeps occupied / free only (max likelihood): ``occupied()`` voxels, glass included, go in
        at ``clamp_max``; other observed voxels with negative log-odds at ``clamp_min``; the glass
        label is lost."""
        try:
            import pyoctomap
        except ImportError:
            return None
        cfg, n = self.config, self.block_count
        occ_centres, _ = self.occupied()
        glass = self._glass[:n] > cfg.glass_threshold
        free = self._observed[:n] & (self._log_odds[:n] < 0) & ~glass
        tree = pyoctomap.OcTree(cfg.resolution_m)
        tree.setClampingThresMin(1.0 / (1.0 + math.exp(-cfg.clamp_min)))
        tree.setClampingThresMax(1.0 / (1.0 + math.exp(-cfg.clamp_max)))
        tree.updateNodes(self._centres(free), float(cfg.clamp_min), lazy_eval=True)
        tree.updateNodes(occ_centres, float(cfg.clamp_max), lazy_eval=True)
        tree.updateInnerOccupancy()
        return _atomic(Path(path), lambda tmp: tree.writeBinary(str(tmp)))


class _Window:
    """Block-aligned dense voxel box covering one frame, for O(N) deduplication by scatter.

    Voxels are indexed row-major over the window (int32: a window spans far fewer than 2^31 voxels).
    """

    def __init__(self, lo_m: np.ndarray, hi_m: np.ndarray, res: float, b: int):
        self.res = res
        # One voxel of margin: every ray sample, endpoints included, lies at least a voxel inside.
        self.lo = (np.floor(lo_m / res).astype(np.int64) - 1) // b * b
        hi = (np.floor(hi_m / res).astype(np.int64) + 1) // b * b + b
        self.shape = tuple(int(s) for s in hi - self.lo)
        self.blocks = tuple(s // b for s in self.shape)
        self.size = int(np.prod(self.shape))
        if self.size >= 2 ** 31:
            raise InputError(f"one frame spans {self.shape} voxels; voxel.max_range_m bounds it")

    def linear(self, points_m: np.ndarray, coarse: int = 1) -> np.ndarray:
        """Linear index of each point's voxel, or of its cell on a lattice ``coarse`` voxels wide."""
        ijk = (np.floor(points_m / self.res).astype(np.int64) - self.lo) // coarse
        return np.ravel_multi_index(ijk.T, self.lattice(coarse))

    def lattice(self, coarse: int) -> tuple[int, ...]:
        return tuple(-(-n // coarse) for n in self.shape)

    def ray_voxels(self, origin_m: np.ndarray, ends_m: np.ndarray, step_voxels: float,
                   t0: np.ndarray | float = 0.0, t1: np.ndarray | float = 1.0) -> np.ndarray:
        """Linear indices (int32) of samples every ``step_voxels`` voxels along the part [t0, t1]
        (fractions of the length, both ends included; scalars or one per ray) of each ray from
        ``origin_m`` to ``ends_m`` (R, 3); computed in window voxel units, float32, one axis at a time."""
        start = (origin_m / self.res - self.lo).astype(np.float32)  # (3,) in window voxel units
        delta = np.ascontiguousarray(((ends_m / self.res - self.lo).astype(np.float32) - start).T)  # (3, R)
        t0 = np.broadcast_to(np.float32(t0), (len(ends_m),))
        t1 = np.broadcast_to(np.float32(t1), (len(ends_m),))
        length = np.sqrt(np.einsum("ij,ij->j", delta, delta))
        count = (length * (t1 - t0) / np.float32(step_voxels)).astype(np.int32) + 2
        step_t = np.float32(step_voxels) / np.maximum(length, np.float32(1e-6))
        # Sample k of a ray at t0 + k * step, clamped to t1 (np.repeat spreads per-ray values to samples).
        first = np.cumsum(count, dtype=np.int32) - count
        t = np.arange(int(count.sum()), dtype=np.float32)
        t -= np.repeat(first.astype(np.float32) - t0 / step_t, count)
        t *= np.repeat(step_t, count)
        np.minimum(t, np.repeat(t1, count), out=t)
        lin = None
        for axis in range(3):
            # Samples lie inside the window (one voxel of margin), so truncation is the floor.
            x = np.repeat(delta[axis], count)
            x *= t
            x += start[axis]
            idx = x.astype(np.int32)
            if lin is None:
                lin = idx
            else:
                lin *= np.int32(self.shape[axis])
                lin += idx
        return lin

    def first_per_voxel(self, lin: np.ndarray, coarse: int = 1) -> np.ndarray:
        """Indices into ``lin`` (from ``linear(..., coarse)``) that pick one entry per distinct cell."""
        owner = np.empty(int(np.prod(self.lattice(coarse))), np.int64)  # only cells written below are read
        idx = np.arange(len(lin))
        owner[lin] = idx
        return np.flatnonzero(owner[lin] == idx)


def _flatnonzero_sparse(flags: np.ndarray) -> np.ndarray:
    """``np.flatnonzero`` of a uint8 array whose length is a multiple of 8, mostly zeros: finds the
    nonzero 8-byte words first."""
    words = np.flatnonzero(flags.view(np.uint64))
    sub = np.nonzero(flags.reshape(-1, 8)[words])
    return words[sub[0]] * 8 + sub[1]


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {a.shape}")
    return a if np.isfinite(a).all() else a[np.isfinite(a).all(axis=1)]


def _glass_weights(weights, n: int) -> np.ndarray:
    """(n,) float32 weights in (0, 1]: ``weights`` checked, or ones."""
    if weights is None:
        return np.ones(n, np.float32)
    w = np.asarray(weights, np.float32)
    if w.shape != (n,):
        raise InputError(f"glass_weights must have shape ({n},), one per glass point, got {w.shape}")
    if not (np.isfinite(w).all() and (w > 0).all() and (w <= 1).all()):
        raise InputError("glass_weights must lie in (0, 1]")
    return w


def _sq_dist(points_m: np.ndarray, origin_m: np.ndarray) -> np.ndarray:
    d = points_m - origin_m
    return np.einsum("ij,ij->i", d, d)


def _local(ijk: np.ndarray, b: int) -> np.ndarray:
    return (ijk[:, 0] * b + ijk[:, 1]) * b + ijk[:, 2]


def _grow(a: np.ndarray, capacity: int) -> np.ndarray:
    out = np.zeros((capacity,) + a.shape[1:], a.dtype)
    out[: len(a)] = a
    return out


_EMPTY_PLY = ("ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar glass\n"
              "property float log_odds\nend_header\n")


def _colours(is_glass: np.ndarray) -> np.ndarray:
    return np.where(is_glass[:, None], _GLASS_RGB, _OTHER_RGB).astype(np.uint8)


def _atomic(path: Path, write) -> Path:
    """Have ``write(tmp_path)`` create a temp file beside ``path`` (same suffix, so writers that pick the
    format by extension still work), then move it over ``path`` with ``os.replace``."""
    tmp = path.parent / f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}"
    try:
        if write(tmp) is False or not tmp.exists():
            raise GlassnavError(f"could not write {path}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
