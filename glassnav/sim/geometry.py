"""A scene as rectangles in open3d ray-casting scenes, with what every surface is made of.

Every element of a scene is a set of rectangles (walls, panes, frame bars, box faces, floor,
ceiling): ``origin + a * u + b * v`` for a, b in [0, 1]. Two ray-casting scenes share them: ``full``
(everything) and ``opaque`` (without glass and mirrors), which gives what a ray sees behind a pane
in one cast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from glassnav.sim.scene import Glass, Scene

#: Surface kinds. GLASS and MIRROR are the transparent/reflective panes.
WALL, GLASS, MIRROR, FRAME, BOX, FLOOR, CEILING = range(7)
KIND_NAMES = ("wall", "glass", "mirror", "frame", "box", "floor", "ceiling")
MATERIAL_IDS = {"plaster": 0, "concrete": 1, "brick": 2, "wood": 3, "metal": 4, "glass": 5, "floor": 6,
                "ceiling": 7}


@dataclass(frozen=True)
class Surfaces:
    """Per-surface arrays, indexed by surface id (S surfaces)."""

    origin: np.ndarray  # (S, 3)
    u: np.ndarray  # (S, 3) first edge
    v: np.ndarray  # (S, 3) second edge
    normal: np.ndarray  # (S, 3) unit, u x v
    kind: np.ndarray  # (S,) int
    material: np.ndarray  # (S,) int, MATERIAL_IDS
    tint: np.ndarray  # (S, 3) glass transmission, 1 for opaque surfaces
    element: np.ndarray  # (S,) index of the wall / pane / box it belongs to, -1 for floor, ceiling

    def __len__(self) -> int:
        return len(self.kind)

    def local_uv_m(self, ids: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N, 2) texture coordinates in metres along u and v of each point's surface."""
        rel = points - self.origin[ids]
        u, v = self.u[ids], self.v[ids]
        lu, lv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
        return np.stack([(rel * u).sum(axis=1) / lu, (rel * v).sum(axis=1) / lv], axis=1)


@dataclass
class SceneGeometry:
    surfaces: Surfaces
    full: object  # open3d.t.geometry.RaycastingScene
    opaque: object
    full_ids: np.ndarray  # geometry id in ``full`` -> surface id
    opaque_ids: np.ndarray
    # A point (x, y) on the side the scene is seen from (interior_xy): a mirror hung on a wall
    # reflects towards it, and shows the wall's back to the far side. None: both sides reflect.
    interior_xy: np.ndarray | None = None

    def cast(self, origins: np.ndarray, dirs: np.ndarray, which: str = "full") -> tuple[np.ndarray, np.ndarray]:
        """First hit of rays (N, 3) along unit or scaled ``dirs``: (t (N,), surface id (N,), -1 = miss).

        t is in units of |dirs|, so rays with z = 1 in the camera frame give z-depth directly.
        """
        import open3d as o3d

        scene, ids = (self.full, self.full_ids) if which == "full" else (self.opaque, self.opaque_ids)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        sid = np.full(len(t), -1, np.int64)
        sid[hit] = ids[gid[hit]]
        return t, sid


def interior_xy(scene: Scene) -> np.ndarray:
    """Where the scene is seen from: the mean of its trajectory's waypoints, else its bounds' centre."""
    if scene.trajectory is not None:
        return np.mean([(x, y) for x, y, _ in scene.trajectory.waypoints], axis=0)
    x0, y0, x1, y1 = scene.bounds_xy()
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


def _rect(origin, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.asarray(origin, float), np.asarray(u, float), np.asarray(v, float)


def _vertical(start, end, bottom: float, top: float):
    """A vertical rectangle over the segment start -> end, between two heights."""
    return _rect([start[0], start[1], bottom], [end[0] - start[0], end[1] - start[1], 0.0], [0, 0, top - bottom])


def _pane_parts(g: Glass, ceiling_m: float) -> list[tuple[int, tuple]]:
    """The pane itself and its opaque frame bars; a window also gets a sill and a lintel wall."""
    start, end = np.asarray(g.start, float), np.asarray(g.end, float)
    width = float(np.linalg.norm(end - start))
    along = (end - start) / width
    f = g.frame_m
    kind = MIRROR if g.kind == "mirror" else GLASS
    a, b = start + along * f, end - along * f
    # A pane standing on the floor sits in a flush floor channel: no bottom bar.
    low = g.bottom_m + f if g.bottom_m > 0 else 0.0
    parts = [(kind, _vertical(a, b, low, g.top_m - f))]
    if f > 0:
        parts += [(FRAME, _vertical(start, end, g.top_m - f, g.top_m)),
                  (FRAME, _vertical(start, a, low, g.top_m - f)),
                  (FRAME, _vertical(b, end, low, g.top_m - f))]
        if g.bottom_m > 0:
            parts.append((FRAME, _vertical(start, end, g.bottom_m, low)))
    if g.kind == "window":
        if g.bottom_m > 0:
            parts.append((WALL, _vertical(start, end, 0.0, g.bottom_m)))
        if g.top_m < ceiling_m:
            parts.append((WALL, _vertical(start, end, g.top_m, ceiling_m)))
    return parts


def _box_faces(b) -> list[tuple]:
    c, s = math.cos(math.radians(b.yaw_deg)), math.sin(math.radians(b.yaw_deg))
    ex, ey = np.array([c, s, 0.0]) * b.size[0], np.array([-s, c, 0.0]) * b.size[1]
    ez = np.array([0.0, 0.0, b.size[2]])
    o = np.array([b.center[0], b.center[1], 0.0]) - ex / 2 - ey / 2
    return [_rect(o, ex, ez), _rect(o + ey, ez, ex), _rect(o, ez, ey), _rect(o + ex, ey, ez),
            _rect(o + ez, ex, ey), _rect(o, ey, ex)]


def build(scene: Scene, margin_m: float = 2.0) -> SceneGeometry:
    """Rectangles of every element plus floor and ceiling, in two ray-casting scenes."""
    import open3d as o3d

    rows: list[tuple] = []  # (kind, material name, tint, element, rect)
    for i, w in enumerate(scene.walls):
        rows.append((WALL, w.material, (1.0, 1.0, 1.0), i, _vertical(w.start, w.end, 0.0, w.height_m)))
    for i, g in enumerate(scene.glass):
        for kind, rect in _pane_parts(g, scene.ceiling_m):
            material = {GLASS: "glass", MIRROR: "glass", FRAME: "metal"}.get(kind, "plaster")
            rows.append((kind, material, g.tint if kind == GLASS else (1.0, 1.0, 1.0), i, rect))
    for i, b in enumerate(scene.boxes):
        rows += [(BOX, b.material, (1.0, 1.0, 1.0), i, r) for r in _box_faces(b)]
    x0, y0, x1, y1 = scene.bounds_xy()
    x0, y0, x1, y1 = x0 - margin_m, y0 - margin_m, x1 + margin_m, y1 + margin_m
    rows.append((FLOOR, "floor", (1.0, 1.0, 1.0), -1, _rect([x0, y0, 0], [x1 - x0, 0, 0], [0, y1 - y0, 0])))
    rows.append((CEILING, "ceiling", (1.0, 1.0, 1.0), -1,
                 _rect([x0, y0, scene.ceiling_m], [0, y1 - y0, 0], [x1 - x0, 0, 0])))

    origin = np.array([r[4][0] for r in rows])
    u = np.array([r[4][1] for r in rows])
    v = np.array([r[4][2] for r in rows])
    normal = np.cross(u, v)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    surfaces = Surfaces(origin, u, v, normal, np.array([r[0] for r in rows]),
                        np.array([MATERIAL_IDS[r[1]] for r in rows]), np.array([r[2] for r in rows], float),
                        np.array([r[3] for r in rows]))

    full, opaque = o3d.t.geometry.RaycastingScene(), o3d.t.geometry.RaycastingScene()
    full_ids, opaque_ids = [], []
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    for sid in range(len(rows)):
        o, a, b = origin[sid], u[sid], v[sid]
        verts = np.array([o, o + a, o + a + b, o + b], np.float32)
        full.add_triangles(verts, tris)
        full_ids.append(sid)
        if surfaces.kind[sid] not in (GLASS, MIRROR):
            opaque.add_triangles(verts, tris)
            opaque_ids.append(sid)
    return SceneGeometry(surfaces, full, opaque, np.array(full_ids), np.array(opaque_ids), interior_xy(scene))
