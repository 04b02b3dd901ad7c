"""How good the radar prior is, and how its threshold tau changes that, on a dataset's scenes.

Takes a dataset written by ``glassnav simulate --dataset``, renders the radar and depth of its
``--split`` scenes again at the stored poses (daylight; neither depends on light) and builds the
prior with each ``--taus`` value (metres: a pixel is a glass candidate where depth exceeds d_r + tau
or is missing). Prints the prior's pixel IoU, precision and recall against the ground truth, and
how many frames have a prior that lies all off the glass (a false echo).

    python examples/prior_quality.py DATA --taus 0.1,0.3,0.5,0.8,1.2
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from glassnav.config import GlassnavConfig
from glassnav.model.data import read_manifest
from glassnav.prior import prior_range, radar_prior
from glassnav.radar import detect
from glassnav.sim import library
from glassnav.sim.geometry import build
from glassnav.sim.simulate import Rig, poses, render_frame


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("data_root")
    p.add_argument("--taus", default="0.1,0.3,0.5,0.8,1.2", help="comma list of prior.tau_m values")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    args = p.parse_args(argv)
    manifest = read_manifest(args.data_root)
    if manifest is None or "config" not in manifest:
        raise SystemExit(f"{args.data_root}: no manifest.json with the config (write it with glassnav simulate)")
    config = GlassnavConfig.from_dict(manifest["config"])
    names = sorted(n for n, s in manifest["splits"].items() if s == args.split)
    frames = {}
    for f in manifest["frames"]:
        if f["split"] == args.split:
            frames[f["scene"]] = max(frames.get(f["scene"], 0), int(f["file"].rsplit("_", 1)[1].split(".")[0]) + 1)
    taus = [float(t) for t in args.taus.split(",")]
    counts = np.zeros((len(taus), 5))  # tp, fp, fn, frames with a false prior, frames with a prior
    for name in names:
        scene = library.resolve(name).with_lighting("daylight")
        rig = Rig.for_scene(scene, (manifest["camera"]["width"], manifest["camera"]["height"]))
        geometry = build(scene)
        for i, world_from_base in enumerate(poses(scene, frames.get(name))):
            frame, iq = render_frame(geometry, scene, rig, world_from_base, i)
            range_m = prior_range(detect(iq, rig.radar, config.peaks), config.prior, config.peaks.method)
            depth_m = frame.depth.astype(np.float32) * np.float32(rig.camera.depth_scale_m)
            gt = frame.glass_mask
            for k, tau in enumerate(taus):
                prior = radar_prior(depth_m, range_m, rig.camera, rig.camera_from_radar,
                                    dataclasses.replace(config.prior, tau_m=tau), rig.radar.beamwidth_deg).astype(bool)
                counts[k] += [(prior & gt).sum(), (prior & ~gt).sum(), (~prior & gt).sum(),
                              prior.any() and not (prior & gt).any(), prior.any()]
    rows = []
    for tau, (tp, fp, fn, false_frames, prior_frames) in zip(taus, counts):
        row = {"tau_m": tau, "iou": tp / max(tp + fp + fn, 1), "precision": tp / max(tp + fp, 1),
               "recall": tp / max(tp + fn, 1), "false_prior_frames": int(false_frames),
               "prior_frames": int(prior_frames)}
        rows.append(row)
        print(f"tau {tau:.2f} m: IoU {row['iou']:.3f}, precision {row['precision']:.3f}, recall {row['recall']:.3f}, "
              f"{row['false_prior_frames']} of {row['prior_frames']} frames with a prior have it all off the glass")
    return rows


if __name__ == "__main__":
    main()
