"""How good the radar prior is, and how its threshold tau changes that, on a dataset's scenes.

Takes a dataset written by ``glassnav simulate --dataset``, renders the radar and depth of its
``--split`` scenes again at the stored poses (daylight; neither depends on light) and builds the
prior with each ``--taus`` value (metres: a pixel is a glass candidate where depth exceeds d_r + tau
or is missing). Prints the prior's pixel IoU, precision and recall against the ground truth, and
how many frames have a prior that lies all off the glass (a false echo).

``--surface-step S`` builds every prior with ``prior.surface_step_rel = S`` (see-through pixels on
the surface the camera sees at d_r are dropped; glassnav.prior), ``off`` without that step; by
default as the dataset's manifest says (off for a manifest written before the setting existed).

``--rebuild OUT --tau T`` instead writes a copy of the dataset whose radar masks are rebuilt at
tau = T (and ``--surface-step``) from the stored depth and d_r, with each scene's own camera, radar
and mounting where it has them as the dataset did (images, ground truth and depth are linked, not
copied), to train and evaluate on another prior without rendering again.

    python examples/prior_quality.py DATA --taus 0.1,0.3,0.5,0.8,1.2
    python examples/prior_quality.py DATA --taus 0.8 --surface-step 0.1
    python examples/prior_quality.py DATA --rebuild DATA_TAU08 --tau 0.8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from glassnav.config import CameraConfig, GlassnavConfig
from glassnav.errors import GlassnavError
from glassnav.model.data import read_manifest
from glassnav.prior import prior_range
from glassnav.radar import detect
from glassnav.sim import library
from glassnav.sim.dataset import frame_poses, stored_prior
from glassnav.sim.geometry import build
from glassnav.sim.simulate import Rig, render_frame


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("data_root")
    p.add_argument("--taus", default="0.1,0.3,0.5,0.8,1.2", help="comma list of prior.tau_m values")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--rebuild", metavar="OUT", help="write a copy of the dataset with the prior rebuilt at --tau")
    p.add_argument("--tau", type=float, default=None, help="with --rebuild: prior.tau_m in metres")
    p.add_argument("--surface-step", default=None, help="prior.surface_step_rel, or off (default: the dataset's)")
    args = p.parse_args(argv)
    manifest = read_manifest(args.data_root)
    if manifest is None or "config" not in manifest:
        raise SystemExit(f"{args.data_root}: no manifest.json with the config (write it with glassnav simulate)")
    config = GlassnavConfig.from_dict(manifest["config"])
    if args.surface_step is None:  # a manifest without the key predates the setting: built without it
        step = manifest["config"].get("prior", {}).get("surface_step_rel")
    else:
        step = None if args.surface_step == "off" else float(args.surface_step)
    config = dataclasses.replace(config, prior=dataclasses.replace(config.prior, surface_step_rel=step))
    if args.rebuild:
        if args.tau is None:
            raise SystemExit("--rebuild needs --tau")
        rebuild(Path(args.data_root), Path(args.rebuild), manifest, config, args.tau)
        return []
    names = sorted(n for n, s in manifest["splits"].items() if s == args.split)
    lighting = manifest["frames"][0]["lighting"]  # every lighting has the same poses
    frames = {n: sum(f["scene"] == n and f["lighting"] == lighting for f in manifest["frames"]) for n in names}
    taus = [float(t) for t in args.taus.split(",")]
    counts = np.zeros((len(taus), 5))  # tp, fp, fn, frames with a false prior, frames with a prior
    for name in names:
        scene = library.resolve(name).with_lighting("daylight")
        rig = Rig.for_scene(scene, (manifest["camera"]["width"], manifest["camera"]["height"]), defaults=config)
        geometry = build(scene)
        views = manifest.get("views", "trajectory")
        for i, world_from_base in enumerate(frame_poses(scene, geometry, rig, views,
                                                        manifest.get("frames_per_scene", frames.get(name)))):
            frame, iq = render_frame(geometry, scene, rig, world_from_base, i)
            range_m = prior_range(detect(iq, rig.radar, config.peaks), config.prior, config.peaks.method)
            gt = frame.glass_mask
            for k, tau in enumerate(taus):
                prior = stored_prior(frame.depth, range_m, rig.camera, rig.camera_from_radar,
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


def rebuild(src: Path, dst: Path, manifest: dict, config: GlassnavConfig, tau_m: float) -> None:
    """The dataset at ``src`` again under ``dst`` with every radar mask rebuilt at ``tau_m``."""
    if dst.exists():
        raise SystemExit(f"{dst}: exists; choose a new folder")
    prior_config = dataclasses.replace(config.prior, tau_m=tau_m)
    for split in {f["split"] for f in manifest["frames"]}:
        (dst / split / "radar_mask").mkdir(parents=True)
        for sub in ("images", "gt_masks", "depth"):
            os.symlink((src / split / sub).resolve(), dst / split / sub)
    rigs: dict[tuple[str, tuple[int, int]], Rig] = {}
    for f in manifest["frames"]:
        depth = cv2.imread(str(src / f["split"] / "depth" / f["file"]), cv2.IMREAD_UNCHANGED)
        # A scene may carry its own camera, radar and mounting; the dataset built its masks with them
        # (Rig.for_scene, the config's where the scene has none), at the size its depth is stored at.
        key = (f["scene"], (depth.shape[1], depth.shape[0]))
        if key not in rigs:
            rigs[key] = _scene_rig(f["scene"], key[1], manifest, config)
        rig = rigs[key]
        prior = stored_prior(depth, f["range_m"], rig.camera, rig.camera_from_radar, prior_config,
                             rig.radar.beamwidth_deg)
        cv2.imwrite(str(dst / f["split"] / "radar_mask" / f["file"]), prior.astype(np.uint8) * 255)
    manifest = json.loads(json.dumps(manifest))
    manifest["config"]["prior"]["tau_m"] = tau_m
    manifest["config"]["prior"]["surface_step_rel"] = config.prior.surface_step_rel
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {dst}: {len(manifest['frames'])} radar masks at tau {tau_m:g} m, "
          f"surface_step_rel {config.prior.surface_step_rel}")


def _scene_rig(name: str, size: tuple[int, int], manifest: dict, config: GlassnavConfig) -> Rig:
    """The camera, radar and mounting the dataset rendered scene ``name`` with, at ``size``."""
    try:
        scene = library.resolve(name)
    except GlassnavError as exc:  # a scene file's name that is not found from here: its own sensors are unknown
        print(f"scene {name!r}: {exc}; its masks use the manifest's camera and the config's radar and "
              f"camera_from_radar", file=sys.stderr)
        return Rig(CameraConfig(**manifest["camera"]), config.radar, np.asarray(config.base_from_camera, float),
                   np.asarray(config.camera_from_radar, float))
    return Rig.for_scene(scene, size, defaults=config)


if __name__ == "__main__":
    main()
