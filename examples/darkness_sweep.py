"""How segmentation holds up as the light goes: the test split's ``dark`` frames re-rendered at other light.

Takes a dataset written by ``glassnav simulate --dataset`` and re-renders the RGB of every ``dark``
test frame (same pose, same sensor noise draw) with the ``dark`` light level's ambient and sky scaled
by each ``--factors`` value (1 = the dataset's own ``dark``, 1/20000 of daylight; lamps are off in
``dark``; 50 gives 1/400 of daylight, where RGB alone still finds most glass). Depth and the
radar do not depend on light, so the stored radar prior and ground truth are reused. Each factor's
frames go into a reference-layout folder and ``glassnav evaluate`` scores the models on it.

    python examples/darkness_sweep.py DATA --factors 1,3,10,50 --out runs/darkness
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from glassnav.model.data import read_manifest
from glassnav.model.evaluate import evaluate, models_from_args
from glassnav.sim import camera as sim_camera
from glassnav.sim import library
from glassnav.sim.geometry import build
from glassnav.sim.dataset import frame_poses
from glassnav.sim.simulate import Rig, render_frame, write_png


def darker_split(data_root: Path, out: Path, factor: float, max_frames: int | None = None) -> Path:
    """A reference-layout folder (test split only) of the dark test frames at ``factor`` x the light."""
    manifest = read_manifest(data_root)
    frames = [r for r in manifest["frames"] if r["split"] == "test" and r["lighting"] == "dark"]
    frames = frames[:max_frames] if max_frames else frames
    dark = sim_camera.LIGHT_LEVELS["dark"]
    level = dataclasses.replace(dark, ambient=dark.ambient * factor, outside=dark.outside * factor,
                                lamp=dark.lamp * factor, panel=dark.panel * factor)
    for sub in ("images", "radar_mask", "gt_masks"):
        (out / "test" / sub).mkdir(parents=True, exist_ok=True)
    size = (manifest["camera"]["width"], manifest["camera"]["height"])
    by_scene: dict[str, list[dict]] = {}
    for r in frames:
        by_scene.setdefault(r["scene"], []).append(r)
    for name, records in by_scene.items():
        scene = library.resolve(name).with_lighting("dark")
        rig, geometry = Rig.for_scene(scene, size), build(scene)
        rendered = sum(r["scene"] == name and r["lighting"] == "dark" for r in manifest["frames"])
        chosen = frame_poses(scene, geometry, rig, manifest.get("views", "trajectory"),  # the poses it rendered
                             manifest.get("frames_per_scene", rendered))
        for r in records:
            i = int(Path(r["file"]).stem.rsplit("_", 1)[1])
            frame, _ = render_frame(geometry, scene, rig, chosen[i], i, lighting=level)  # same noise draw
            write_png(out / "test" / "images" / r["file"], frame.rgb)
            for sub in ("radar_mask", "gt_masks"):
                shutil.copyfile(data_root / "test" / sub / r["file"], out / "test" / sub / r["file"])
    kept = {**manifest, "frames": frames}
    (out / "manifest.json").write_text(json.dumps(kept) + "\n")
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data_root")
    parser.add_argument("--factors", default="1,3,10,50", help="comma list of light factors")
    parser.add_argument("--model", action="append", metavar="NAME=PATH",
                        help="a model to score (repeatable; default: the shipped models)")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="darkness-sweep")
    args = parser.parse_args(argv)
    out = Path(args.out)
    models = models_from_args(args.model)  # the shipped models and the radar overlay by default
    rows = {}
    for factor in (float(f) for f in args.factors.split(",")):
        root = darker_split(Path(args.data_root), out / f"x{factor:g}", factor, args.max_frames)
        result = evaluate(root, models, splits=("mixed",), threads=args.threads)
        rows[factor] = {name: m["iou"] for name, m in result["metrics"]["mixed"].items()}
        mean_dn = float(np.mean([cv2.imread(str(p)).mean() for p in (root / "test" / "images").glob("*.png")]))
        rows[factor]["mean_dn"] = mean_dn
        print(f"x{factor:g} (mean {mean_dn:.1f} DN): " + ", ".join(f"{k} {v:.3f}" for k, v in rows[factor].items()
                                                               if k != "mean_dn"))
    names = [n for n in next(iter(rows.values())) if n != "mean_dn"]
    table = ["| light (x dark) | mean RGB (DN) | " + " | ".join(f"IoU {n}" for n in names) + " |",
             "| --- | --- | " + " | ".join("---" for _ in names) + " |"]
    table += [f"| {f:g} | {r['mean_dn']:.1f} | " + " | ".join(f"{r[n]:.3f}" for n in names) + " |"
              for f, r in rows.items()]
    (out / "results.md").write_text("\n".join(table) + "\n")
    (out / "results.json").write_text(json.dumps({"factors": rows, "data_root": str(args.data_root),
                                                  "models": {k: str(v) for k, v in models.items()}}, indent=1) + "\n")
    print("\n".join(table))
    return rows


if __name__ == "__main__":
    main()
