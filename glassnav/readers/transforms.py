"""Transforms of a ROS 2 bag: time series of poses, the static tf tree, interpolation, nearest-stamp
matching. World and sensor frames as tf names them; stamps in ns; 4 x 4 rigid matrices."""

from __future__ import annotations

import logging
import math

import numpy as np

from glassnav.geometry import matrix_to_quaternion, quaternion_to_matrix

log = logging.getLogger("glassnav")


class _Series:
    """Rigid transforms over time; :meth:`at` interpolates (linear + slerp) between the samples either
    side of a stamp when both are within the tolerance, else takes the nearest within it."""

    def __init__(self):
        self._samples: list[tuple[int, np.ndarray]] = []

    def add(self, stamp_ns: int, matrix: np.ndarray) -> None:
        self._samples.append((stamp_ns, matrix))

    def finish(self) -> None:
        self._samples.sort(key=lambda s: s[0])
        self.stamps_ns = np.asarray([s for s, _ in self._samples], dtype=np.int64)
        self.matrices = [m for _, m in self._samples]

    def at(self, stamp_ns: int, tol_ns: int) -> np.ndarray | None:
        if not len(self.stamps_ns):
            return None
        i = int(np.searchsorted(self.stamps_ns, stamp_ns))
        if i < len(self.stamps_ns) and self.stamps_ns[i] == stamp_ns:
            return self.matrices[i]
        before = stamp_ns - self.stamps_ns[i - 1] if i > 0 else None
        after = self.stamps_ns[i] - stamp_ns if i < len(self.stamps_ns) else None
        if before is not None and after is not None and before <= tol_ns and after <= tol_ns:
            return interpolate(self.matrices[i - 1], self.matrices[i], before / (before + after))
        best = min((d, k) for d, k in ((before, i - 1), (after, i)) if d is not None)
        return self.matrices[best[1]] if best[0] <= tol_ns else None


class _TfTree:
    """A tf tree: every child frame has one parent and a static transform or a series over time."""

    def __init__(self):
        self._parent: dict[str, str] = {}
        self._static: dict[str, np.ndarray] = {}  # child -> parent_from_child
        self._dynamic: dict[str, _Series] = {}

    def add(self, parent: str, child: str, parent_from_child: np.ndarray, stamp_ns: int | None) -> None:
        if self._parent.setdefault(child, parent) != parent:
            log.warning("tf: %s already has parent %s; ignoring a transform from %s", child, self._parent[child],
                        parent)
            return
        if stamp_ns is None:
            self._static[child] = parent_from_child
        elif child not in self._static:
            self._dynamic.setdefault(child, _Series()).add(stamp_ns, parent_from_child)

    def finish(self) -> None:
        for series in self._dynamic.values():
            series.finish()

    def frames(self) -> set[str]:
        return set(self._parent) | set(self._parent.values())

    def lookup(self, target: str, source: str, stamp_ns: int | None = None, tol_ns: int = 0,
               any_time: bool = False) -> tuple[np.ndarray | None, str]:
        """(target_from_source, "") or (None, why). Static links only unless ``stamp_ns`` is given;
        ``any_time`` only asks whether a chain exists."""
        target, source = target.lstrip("/"), source.lstrip("/")
        up_source, up_target = self._to_root(source), self._to_root(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            known = self.frames()
            absent = [f for f in (target, source) if f not in known]
            return None, f"frame {' and '.join(absent)} not in tf" if absent else "the frames are not connected"
        ancestor_from = []
        for chain in (up_source, up_target):
            m = np.eye(4)
            for child in chain[:chain.index(common)]:
                if child in self._static:
                    link = self._static[child]
                elif any_time:
                    link = np.eye(4)
                elif stamp_ns is None:
                    return None, f"{self._parent[child]} -> {child} is not static"
                else:
                    link = self._dynamic[child].at(stamp_ns, tol_ns)
                    if link is None:
                        return None, f"no {self._parent[child]} -> {child} transform near {stamp_ns} ns"
                m = link @ m
            ancestor_from.append(m)
        return rigid_inverse(ancestor_from[1]) @ ancestor_from[0], ""

    def _to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._parent and len(chain) <= len(self._parent):
            chain.append(self._parent[chain[-1]])
        return chain


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def interpolate(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """The rigid transform a fraction ``f`` of the way from ``a`` to ``b``: translation linear,
    rotation by slerp."""
    qa, qb = np.array(matrix_to_quaternion(a[:3, :3])), np.array(matrix_to_quaternion(b[:3, :3]))
    dot = float(qa @ qb)
    if dot < 0:
        qb, dot = -qb, -dot
    if dot > 0.9995:  # nearly equal: slerp's sin(theta) would divide by almost zero
        q = qa + f * (qb - qa)
    else:
        theta = math.acos(dot)
        q = (math.sin((1 - f) * theta) * qa + math.sin(f * theta) * qb) / math.sin(theta)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(*(q / np.linalg.norm(q)))
    out[:3, 3] = (1 - f) * a[:3, 3] + f * b[:3, 3]
    return out


def nearest(reference_ns: np.ndarray, stamps_ns: np.ndarray, tol_ns: int) -> np.ndarray:
    """For every reference stamp, the index into ``stamps_ns`` of the nearest stamp within ``tol_ns``
    (the earlier on a tie), or -1."""
    out = np.full(len(reference_ns), -1, dtype=np.int64)
    if len(stamps_ns) == 0 or len(reference_ns) == 0:
        return out
    order = np.argsort(stamps_ns, kind="stable")
    s = stamps_ns[order]
    hi = np.minimum(np.maximum(np.searchsorted(s, reference_ns), 1), len(s) - 1)  # the later neighbour
    lo = np.maximum(hi - 1, 0)
    pick = np.where(np.abs(reference_ns - s[lo]) <= np.abs(s[hi] - reference_ns), lo, hi)
    ok = np.abs(s[pick] - reference_ns) <= tol_ns
    out[ok] = order[pick[ok]]
    return out
