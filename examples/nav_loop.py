"""GlassCostmap inside a navigation loop.

Feeds the frames of a recorded session (or, without one, of a simulated corridor with glass doors)
to ``GlassCostmap.update`` one at a time, as a robot's loop would, skips the frames the recording
could not produce or that glassnav rejects, and every ``--publish-every`` frames takes the costmap a
planner would get. At the end it writes the nav2 map, the glass keepout mask and the costmap.

    python examples/nav_loop.py SESSION --out maps/
    python examples/nav_loop.py --frames 40 --out maps/          # simulated glass_door_corridor
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

import glassnav
from glassnav.costmap import LETHAL_COST
from glassnav.readers import FrameFailure


def simulated_session(out_dir: str, frames: int) -> glassnav.Session:
    from glassnav.sim import library
    from glassnav.sim.simulate import simulate_session

    scene = library.builtin("glass_door_corridor")
    return glassnav.Session.open(simulate_session(scene, out_dir, size=(320, 240), max_frames=frames))


def run(session: glassnav.Session, out_dir: str, model: str = "default", publish_every: int = 10,
        max_frames: int | None = None) -> dict:
    config = glassnav.GlassnavConfig()
    config.model.path = model  # "default": the shipped GlassFormer; "none": the radar prior alone
    costmap = glassnav.GlassCostmap.from_session(session, config)
    used, skipped, update_ms = 0, [], []
    for frame in session.frames():
        if max_frames is not None and used + len(skipped) >= max_frames:
            break
        if isinstance(frame, FrameFailure):  # a file the recording could not give: the map is untouched
            skipped.append((frame.index, str(frame.error)))
            continue
        t0 = time.perf_counter()
        try:
            result = costmap.update(frame.rgb, frame.depth, frame.radar, frame.world_from_base)
        except glassnav.InputError as exc:  # a rejected frame leaves the map as it was
            skipped.append((frame.index, str(exc)))
            continue
        update_ms.append((time.perf_counter() - t0) * 1e3)
        used += 1
        if used % publish_every == 0:
            costs = costmap.costmap()  # what a planner gets: uint8 nav2 costs, 255 unknown
            d_r = "none" if result.range_m is None else f"{result.range_m:.2f} m"
            print(f"frame {frame.index:4d}: d_r {d_r:>7}, {int(result.glass_mask.sum()):6d} glass px, "
                  f"{int((costs == LETHAL_COST).sum()):5d} lethal cells, update {update_ms[-1]:.1f} ms")
    paths = costmap.export(out_dir)
    occupancy = costmap.occupancy()
    summary = {"frames": used, "skipped": skipped, "median_update_ms": float(np.median(update_ms)) if update_ms else None,
               "occupied_cells": int((occupancy == 100).sum()), "files": {k: str(v) for k, v in paths.items()}}
    median = "n/a" if summary["median_update_ms"] is None else f"{summary['median_update_ms']:.1f} ms"
    print(f"{used} frames ({len(skipped)} skipped), median update {median}, "
          f"{summary['occupied_cells']} occupied cells; wrote {', '.join(sorted(summary['files']))} to {out_dir}")
    return summary


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", nargs="?", help="session folder (default: simulate glass_door_corridor)")
    parser.add_argument("--out", default="nav-loop-maps", help="folder for the maps")
    parser.add_argument("--model", default="default", help="weights file, 'default' or 'none'")
    parser.add_argument("--frames", type=int, default=None, help="at most this many frames")
    parser.add_argument("--publish-every", type=int, default=10)
    args = parser.parse_args(argv)
    if args.session:
        return run(glassnav.Session.open(args.session), args.out, args.model, args.publish_every, args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        session = simulated_session(tmp, args.frames or 60)
        return run(session, args.out, args.model, args.publish_every)


if __name__ == "__main__":
    main()
