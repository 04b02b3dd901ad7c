"""Built-in scenes shipped with glassnav, and a procedural generator of random glass layouts."""

from __future__ import annotations

import math
from importlib import resources

import numpy as np

from glassnav.sim.scene import LIGHTING, MATERIALS, Box, Glass, Scene, SceneError, Trajectory, Wall, load_scene

DEMO_SCENE = "glass_door_corridor"


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("glassnav.sim").joinpath("scenes").iterdir()
                  if p.name.endswith(".json"))


def builtin(name: str) -> Scene:
    """A built-in scene by name (see ``builtin_names``)."""
    if name not in builtin_names():
        raise SceneError(f"no built-in scene '{name}'; built-in scenes: {', '.join(builtin_names())}")
    with resources.as_file(resources.files("glassnav.sim").joinpath("scenes", f"{name}.json")) as path:
        return load_scene(path)


def resolve(name_or_path: str) -> Scene:
    """A scene file path, the name of a built-in scene, or ``generated_<seed>`` (:func:`generate`'s
    names, as dataset manifests list them)."""
    if name_or_path.endswith(".json") or "/" in name_or_path:
        return load_scene(name_or_path)
    prefix, _, seed = name_or_path.partition("generated_")
    if not prefix and seed.isdigit():
        return generate(int(seed))
    return builtin(name_or_path)


def generate(seed: int) -> Scene:
    """A random rectangular room with glass: partitions, doors and windows, boxes, a lighting
    condition, and a trajectory that faces each pane squarely at 1.2 - 3 m (the radar sees glass
    only near normal incidence). The same seed gives the same scene.

    Known limits (docs/scene-format.md counts them): boxes may stand on the trajectory, its legs may
    cross a pane, the mirror may overlap a pane in its plane, and doors have no wall above them. Fixing
    them changes every generated scene, so it waits for the next regeneration of the training data."""
    rng = np.random.default_rng(seed)
    w, d = rng.uniform(6.0, 12.0), rng.uniform(5.0, 9.0)
    ceiling = float(rng.uniform(2.5, 3.2))
    mat = lambda: str(rng.choice(MATERIALS[:4]))  # noqa: E731 - walls are rarely metal
    walls: list[Wall] = []
    glass: list[Glass] = []
    corners = [(0.0, 0.0), (w, 0.0), (w, d), (0.0, d)]
    # Each room side: plain wall, or wall with a window / glass door / a full glass section in it.
    for k in range(4):
        a, b = np.array(corners[k]), np.array(corners[(k + 1) % 4])
        length = float(np.linalg.norm(b - a))
        kind = rng.choice(["plain", "window", "door", "wall"], p=[0.3, 0.3, 0.2, 0.2])
        if kind == "plain" or length < 3.0:
            walls.append(Wall(tuple(a), tuple(b), ceiling, mat()))
            continue
        width = float(rng.uniform(0.9, 1.2)) if kind == "door" else float(rng.uniform(1.2, min(4.0, length - 1.0)))
        s0 = float(rng.uniform(0.5, length - width - 0.5))
        p0, p1 = a + (b - a) * s0 / length, a + (b - a) * (s0 + width) / length
        m = mat()
        walls += [Wall(tuple(a), tuple(p0), ceiling, m), Wall(tuple(p1), tuple(b), ceiling, m)]
        bottom = float(rng.uniform(0.3, 0.9)) if kind == "window" else 0.0
        top = ceiling if kind == "wall" else float(rng.uniform(2.0, min(2.4, ceiling)))
        glass.append(Glass(tuple(p0), tuple(p1), bottom, top, str(kind), float(rng.uniform(0.0, 0.08)),
                           tuple(float(t) for t in rng.uniform(0.85, 1.0, 3))))
    # An inner glass partition across the room, sometimes.
    if rng.random() < 0.6:
        x = float(rng.uniform(0.35, 0.65) * w)
        y0, y1 = sorted(rng.uniform(0.5, d - 0.5, 2))
        if y1 - y0 > 1.0:
            glass.append(Glass((x, float(y0)), (x, float(y1)), 0.0, ceiling, "wall", float(rng.uniform(0.0, 0.06))))
    if rng.random() < 0.3:
        side = (w, float(rng.uniform(1.5, d - 2.5)))
        glass.append(Glass(side, (w, side[1] + 1.0), 0.3, 2.0, "mirror", 0.03))
    boxes = []
    for _ in range(int(rng.integers(0, 4))):
        size = (float(rng.uniform(0.4, 1.6)), float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.4, 1.8)))
        centre = (float(rng.uniform(1.0, w - 1.0)), float(rng.uniform(1.0, d - 1.0)))
        boxes.append(Box(centre, size, float(rng.uniform(0, 180)), str(rng.choice(MATERIALS))))
    waypoints = _facing_waypoints(glass, w, d, rng)
    return Scene(name=f"generated_{seed}", seed=seed, walls=tuple(walls), glass=tuple(glass), boxes=tuple(boxes),
                 lighting=str(rng.choice(LIGHTING)), trajectory=Trajectory(tuple(waypoints), 0.5, 5.0),
                 ceiling_m=ceiling)


def _facing_waypoints(glass: list[Glass], w: float, d: float, rng: np.random.Generator) -> list[tuple]:
    """Stand 1.2 - 3 m in front of each pane's middle, facing it, and slide along it."""
    waypoints = [(w / 2, d / 2, float(rng.uniform(-180, 180)))]
    for g in glass:
        a, b = np.array(g.start), np.array(g.end)
        mid, along = (a + b) / 2, (b - a) / np.linalg.norm(b - a)
        normal = np.array([-along[1], along[0]])
        if normal @ (np.array([w / 2, d / 2]) - mid) < 0:
            normal = -normal  # towards the room's inside
        dist = float(rng.uniform(1.2, 3.0))
        stand = np.clip(mid + normal * dist, 0.6, [w - 0.6, d - 0.6])
        yaw = math.degrees(math.atan2(-normal[1], -normal[0]))
        slide = along * min(0.4, float(np.linalg.norm(b - a)) / 3)
        for p in (stand - slide, stand + slide):
            q = np.clip(p, 0.6, [w - 0.6, d - 0.6])
            waypoints.append((float(q[0]), float(q[1]), yaw))
    if len(waypoints) == 1:
        waypoints.append((w / 2, d / 2, waypoints[0][2] + 90.0))
    return waypoints
