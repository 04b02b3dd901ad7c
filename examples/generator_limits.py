"""Count the generator's known limits over a range of seeds (docs/scene-format.md quotes the counts).

    python examples/generator_limits.py --seeds 200

For each generated scene: trajectory poses standing inside a box, trajectory legs that cross a pane,
mirrors overlapping a pane in their plane, and glass doors under an open gap to the ceiling. Nothing
is rendered; it takes seconds.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from glassnav.sim.library import generate
from glassnav.sim.trajectory import sample


def _crosses(p, q, a, b) -> bool:
    """Segments p-q and a-b cross properly (2D)."""
    def side(u, v, w):
        return (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])
    return side(p, q, a) * side(p, q, b) < 0 and side(a, b, p) * side(a, b, q) < 0


def _inside_box(xy: np.ndarray, box) -> np.ndarray:
    c, s = math.cos(math.radians(box.yaw_deg)), math.sin(math.radians(box.yaw_deg))
    d = xy - np.asarray(box.center)
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(u) < box.size[0] / 2) & (np.abs(v) < box.size[1] / 2)


def _overlap_in_plane(m, g, tol_m: float = 1e-6) -> bool:
    """Mirror m and pane g lie on one line and overlap along it and in height."""
    a, b = np.asarray(m.start, float), np.asarray(m.end, float)
    along = (b - a) / np.linalg.norm(b - a)
    normal = np.array([-along[1], along[0]])
    ga, gb = np.asarray(g.start, float), np.asarray(g.end, float)
    if abs(normal @ (ga - a)) > tol_m or abs(normal @ (gb - a)) > tol_m:
        return False
    s0, s1 = sorted((along @ (ga - a), along @ (gb - a)))
    return min(s1, along @ (b - a)) > max(s0, 0.0) and min(g.top_m, m.top_m) > max(g.bottom_m, m.bottom_m)


def count(seeds: range) -> dict:
    out = {"scenes": 0, "poses": 0, "scenes_with_poses_in_a_box": 0, "poses_in_a_box": 0,
           "scenes_driving_through_glass": 0, "mirrors_over_a_pane": 0, "doors_open_above": 0}
    for seed in seeds:
        scene = generate(seed)
        xy = sample(scene.trajectory)[:, :2]
        out["scenes"] += 1
        out["poses"] += len(xy)
        in_box = sum(int(_inside_box(xy, box).sum()) for box in scene.boxes)
        out["poses_in_a_box"] += in_box
        out["scenes_with_poses_in_a_box"] += in_box > 0
        legs = scene.trajectory.waypoints
        out["scenes_driving_through_glass"] += any(
            _crosses(legs[i][:2], legs[i + 1][:2], g.start, g.end)
            for i in range(len(legs) - 1) for g in scene.glass if g.kind != "mirror")
        mirrors = [g for g in scene.glass if g.kind == "mirror"]
        out["mirrors_over_a_pane"] += sum(_overlap_in_plane(m, g) for m in mirrors for g in scene.glass
                                          if g.kind != "mirror")
        out["doors_open_above"] += sum(g.kind == "door" and g.top_m < scene.ceiling_m for g in scene.glass)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=200, help="generated scenes 0 .. N-1")
    args = parser.parse_args()
    for key, value in count(range(args.seeds)).items():
        print(f"{key}: {value}")


if __name__ == "__main__":
    main()
