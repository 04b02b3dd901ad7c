"""Views that face the glass: the camera stands in front of a pane and looks at it, as in the
GlassFormer paper's capture (its frames were taken facing glass doors, windows and partitions).

A trajectory's frames (``simulate.poses``) include turns and passes in which the glass sits at the
edge of the view or outside the radar's beam; these views put a pane in front of the camera, near
normal incidence, where the radar sees it.
"""

from __future__ import annotations

import math

import numpy as np

from glassnav.geometry import from_xy_yaw
from glassnav.sim import camera as sim_camera
from glassnav.sim.geometry import GLASS, MIRROR, SceneGeometry, interior_xy
from glassnav.sim.scene import Scene

#: Distance from the pane, metres, and how far the heading may turn off its normal, degrees.
DISTANCE_M = (1.0, 3.0)
YAW_JITTER_DEG = 10.0
#: The point looked at lies at most this far above or below the camera's level, degrees: inside the
#: radar's beam (40 degrees wide), so well inside the camera's vertical field of view.
MAX_ELEVATION_DEG = 20.0
#: Keep the camera this far inside the scene's bounds and off every box, metres.
MARGIN_M = 0.4
TRIES = 50


def facing_glass(scene: Scene, geometry: SceneGeometry, n: int, eye_height_m: float) -> list[np.ndarray]:
    """``n`` world_from_base poses facing the scene's panes in turn (fewer where no clear spot is
    found after TRIES draws); deterministic in ``scene.seed``.

    Each view stands DISTANCE_M from a point in the middle half of a pane, on the side the scene's
    trajectory is on (one in five from the other side, where that lies inside the scene; never for
    a mirror, whose back is its wall), heading at the pane within YAW_JITTER_DEG of its normal, the
    point within MAX_ELEVATION_DEG of level from ``eye_height_m``, with a clear line of sight: the
    first surface the camera's ray to the point meets is that pane.
    """
    if not scene.glass or n <= 0:
        return []
    rng = np.random.default_rng([scene.seed, 0x6A55])
    x0, y0, x1, y1 = scene.bounds_xy()
    lo, hi = np.array([x0, y0]) + MARGIN_M, np.array([x1, y1]) - MARGIN_M
    inside = geometry.interior_xy if geometry.interior_xy is not None else interior_xy(scene)
    out = []
    for k in range(n):
        index = k % len(scene.glass)
        pose = _draw(scene, geometry, index, inside, lo, hi, eye_height_m, rng)
        if pose is not None:
            out.append(pose)
    return out


def _draw(scene, geometry, index, inside, lo, hi, eye_height_m, rng) -> np.ndarray | None:
    g = scene.glass[index]
    a, b = np.asarray(g.start, float), np.asarray(g.end, float)
    along = (b - a) / np.linalg.norm(b - a)
    normal = np.array([-along[1], along[0]])
    if normal @ (inside - a) < 0:
        normal = -normal
    z = float(np.clip(eye_height_m, g.bottom_m + 0.1, g.top_m - 0.1))
    for _ in range(TRIES):
        target = a + (b - a) * rng.uniform(0.25, 0.75)
        far_side = g.kind != "mirror" and rng.random() >= 0.8  # now and then the far side of a partition
        side = -normal if far_side else normal
        distance = rng.uniform(*DISTANCE_M)
        stand = target + side * distance
        if np.any(stand < lo) or np.any(stand > hi) or _in_a_box(scene, stand):
            continue
        if math.degrees(math.atan2(abs(z - eye_height_m), distance)) > MAX_ELEVATION_DEG:
            continue
        ray = np.append(target - stand, z - eye_height_m)
        # The camera's own cast: it settles which of a wall and a mirror hung on it the ray meets.
        _, sid = sim_camera.cast(geometry, np.array([*stand, eye_height_m]), ray[:, None])
        s = geometry.surfaces
        if sid[0] < 0 or s.kind[sid[0]] not in (GLASS, MIRROR) or s.element[sid[0]] != index:
            continue
        yaw = math.atan2(-side[1], -side[0]) + math.radians(rng.uniform(-YAW_JITTER_DEG, YAW_JITTER_DEG))
        return from_xy_yaw(float(stand[0]), float(stand[1]), yaw)
    return None


def _in_a_box(scene: Scene, p: np.ndarray) -> bool:
    for box in scene.boxes:
        c, s = math.cos(math.radians(box.yaw_deg)), math.sin(math.radians(box.yaw_deg))
        d = p - np.asarray(box.center, float)
        u, v = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        if abs(u) < box.size[0] / 2 + MARGIN_M and abs(v) < box.size[1] / 2 + MARGIN_M:
            return True
    return False
