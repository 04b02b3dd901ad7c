"""``glassnav simulate --dataset ROOT``: training data in the reference GlassFormer layout.

```
ROOT/{train,val,test}/images/*.png       RGB
ROOT/{train,val,test}/radar_mask/*.png   the radar prior from glassnav.prior (0 / 255)
ROOT/{train,val,test}/gt_masks/*.png     ground-truth glass (0 / 255)
ROOT/{train,val,test}/depth/*.png        16-bit depth, units of camera.depth_scale_m
ROOT/manifest.json                       every frame: split, scene, lighting, d_r; the views, the config used
```
Splits are by scene, never by frame, so no view of a test scene is seen in training. Every scene is
rendered under each requested lighting condition, so the test split holds a low-light subset
(``dim``/``dark``) and a mixed one; the manifest tags each frame's lighting to select them.

``views="trajectory"`` takes the frames along each scene's trajectory; ``views="facing"`` stands in
front of the panes and looks at them (``sim.views``), as the paper's capture did. ``splits`` renders
only some splits, with the same scene assignment (so a facing test set of a trajectory dataset's
test scenes holds no scene its training split saw).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import multiprocessing
import os
from pathlib import Path

import numpy as np

from glassnav.config import GlassnavConfig
from glassnav.errors import ConfigError
from glassnav.prior import prior_range, radar_prior
from glassnav.radar import detect
from glassnav.sim.geometry import build
from glassnav.sim.scene import LIGHTING, Scene
from glassnav.sim.simulate import Rig, poses, render_frame, write_png
from glassnav.sim.views import facing_glass

log = logging.getLogger("glassnav")

SPLITS = ("train", "val", "test")
LOW_LIGHT = ("dim", "dark")
SUBDIRS = ("images", "radar_mask", "gt_masks", "depth")
VIEWS = ("trajectory", "facing")


def assign_splits(scenes: list[Scene], fractions: tuple[float, float, float] = (0.7, 0.15, 0.15),
                  seed: int = 0) -> dict[str, str]:
    """Scene name -> split, shuffled by ``seed``; val and test get at least one scene each when there
    are three or more."""
    names = sorted(s.name for s in scenes)
    if len(set(names)) != len(names):
        raise ValueError("scene names must be unique to split by scene")
    order = list(np.random.default_rng(seed).permutation(len(names)))
    n = len(names)
    n_test = max(1, round(fractions[2] * n)) if n >= 3 else 0
    n_val = max(1, round(fractions[1] * n)) if n >= 3 else 0
    out = {}
    for rank, i in enumerate(order):
        out[names[i]] = "test" if rank < n_test else "val" if rank < n_test + n_val else "train"
    return out


def simulate_dataset(root: str | os.PathLike, scenes: list[Scene], frames_per_scene: int = 20,
                     lightings: tuple[str, ...] = LIGHTING, size: tuple[int, int] | None = None,
                     config: GlassnavConfig | None = None, seed: int = 0, progress: bool = False,
                     workers: int = 1, views: str = "trajectory", splits: tuple[str, ...] = SPLITS) -> Path:
    """Render ``frames_per_scene`` frames of every scene under each lighting into ``root``.

    ``workers`` > 1 renders scenes in that many processes; every frame depends only on its scene,
    lighting and index, so the files and the manifest are the same for any number of workers."""
    if views not in VIEWS:
        raise ConfigError(f"views: expected one of {VIEWS}, got {views!r}")
    if not splits or set(splits) - set(SPLITS):
        raise ConfigError(f"splits: expected some of {SPLITS}, got {splits!r}")
    root = Path(root)
    held = [str(root / split / "images") for split in SPLITS if any((root / split / "images").glob("*"))]
    if (root / "manifest.json").exists() or held:
        what = "manifest.json" if (root / "manifest.json").exists() else ", ".join(held)
        raise ConfigError(f"{root}: already holds a dataset ({what}); choose another folder (a dataset is never "
                          f"rendered over)")
    if not scenes:
        raise ConfigError(f"{root}: no scenes to render (built-in scenes off and --generated 0?)")
    config = config or GlassnavConfig()
    assigned = assign_splits(scenes, seed=seed)
    if empty := [split for split in splits if split not in assigned.values()]:
        log.warning("%s: no scene falls in %s (%d scene(s) in all; splits are by scene)", root, "/".join(empty),
                    len(scenes))
    for split in splits:
        for sub in SUBDIRS:
            (root / split / sub).mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    jobs = [(scene, root / assigned[scene.name], lightings, frames_per_scene, size, config, views)
            for scene in scenes if assigned[scene.name] in splits]
    bar = tqdm(total=len(jobs), unit="scene", disable=not progress)
    per_scene = []
    pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None
    with pool or contextlib.nullcontext():
        for records in (pool.imap if pool else map)(_render_scene, jobs):
            per_scene.append(records)
            bar.update(1)
    bar.close()
    manifest = {"format": "glassnav-dataset", "version": 1, "splits": assigned, "views": views,
                "frames_per_scene": frames_per_scene,
                "frames": [r for records, _ in per_scene for r in records],
                "camera": per_scene[-1][1] if per_scene else None,
                "lightings": list(lightings), "config": dataclasses.asdict(config)}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return root


def stored_prior(depth: np.ndarray, range_m: float | None, camera, camera_from_radar: np.ndarray, prior_config,
                 beamwidth_deg: float) -> np.ndarray:
    """The radar prior as a dataset stores it, from the 16-bit depth it stores (units of
    ``camera.depth_scale_m``) and the frame's d_r: uint8 (H, W), 1 = glass candidate."""
    depth_m = depth.astype(np.float32) * np.float32(camera.depth_scale_m)
    return radar_prior(depth_m, range_m, camera, camera_from_radar, prior_config, beamwidth_deg)


def frame_poses(scene: Scene, geometry, rig: Rig, views: str, frames_per_scene: int) -> list[np.ndarray]:
    """world_from_base of the frames a dataset renders of ``scene`` (the same under every lighting)."""
    if views == "facing":
        return facing_glass(scene, geometry, frames_per_scene, float(rig.base_from_camera[2, 3]))
    return poses(scene, frames_per_scene)


def _render_scene(job) -> tuple[list[dict], dict | None]:
    """Render one scene under every lighting into its split folder: its manifest records and camera."""
    scene, out, lightings, frames_per_scene, size, config, views = job
    geometry = build(scene)
    records, camera = [], None
    for lighting in lightings:
        lit = scene.with_lighting(lighting)
        rig = Rig.for_scene(lit, size, defaults=config)  # the scene's own sensors, else the config's
        camera = dataclasses.asdict(rig.camera)
        for i, world_from_base in enumerate(frame_poses(lit, geometry, rig, views, frames_per_scene)):
            frame, iq = render_frame(geometry, lit, rig, world_from_base, i)
            range_m = prior_range(detect(iq, rig.radar, config.peaks), config.prior, config.peaks.method)
            prior = stored_prior(frame.depth, range_m, rig.camera, rig.camera_from_radar, config.prior,
                                 rig.radar.beamwidth_deg)
            stem = f"{scene.name}_{lighting}_{i:05d}"
            write_png(out / "images" / f"{stem}.png", frame.rgb)
            write_png(out / "radar_mask" / f"{stem}.png", prior.astype(np.uint8) * 255)
            write_png(out / "gt_masks" / f"{stem}.png", frame.glass_mask.astype(np.uint8) * 255)
            write_png(out / "depth" / f"{stem}.png", frame.depth)
            records.append({"split": out.name, "file": f"{stem}.png", "scene": scene.name, "lighting": lighting,
                            "low_light": lighting in LOW_LIGHT, "range_m": range_m,
                            "glass_fraction": float(frame.glass_mask.mean())})
    return records, camera
