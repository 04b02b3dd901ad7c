"""``glassnav simulate``: a scene driven along its trajectory into a session v1 folder with ground
truth, or many scenes into a training set in the reference GlassFormer layout.

Session: the usual folder plus ``gt/glass/*.png`` (per-pixel glass masks), ``gt/scene.json`` and the
scene's ground-truth map (``gt/map.yaml``/``.pgm`` occupancy, ``gt/glass.yaml``/``.pgm`` glass cells,
``gt/map.npz``). Randomness comes from the scene's seed and the frame index only, so the same scene
gives the same session on every run.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import cv2
import numpy as np

from glassnav.config import CameraConfig, GlassnavConfig, GridConfig, RadarConfig
from glassnav.errors import GlassnavError
from glassnav.exports import save_npz, write_keepout_mask, write_nav2_map
from glassnav.geometry import from_xy_yaw
from glassnav.session import SessionWriter
from glassnav.sim import camera as sim_camera
from glassnav.sim import radar as sim_radar
from glassnav.sim.geometry import build
from glassnav.sim.ground_truth import ground_truth_map
from glassnav.sim.scene import Scene
from glassnav.sim.trajectory import sample


@dataclasses.dataclass(frozen=True)
class Rig:
    """Camera, radar and their mounting, from the scene or glassnav's defaults."""

    camera: CameraConfig
    radar: RadarConfig
    base_from_camera: np.ndarray
    camera_from_radar: np.ndarray

    @classmethod
    def for_scene(cls, scene: Scene, size: tuple[int, int] | None = None,
                  defaults: GlassnavConfig | None = None) -> "Rig":
        """The scene's own camera, radar and mounting where it has them, else ``defaults``' (glassnav's
        defaults when None); the camera scaled to ``size``."""
        defaults = defaults or GlassnavConfig()
        camera = scene.camera or defaults.camera
        if size is not None and size != (camera.width, camera.height):
            camera = camera.scaled_to(*size)
        return cls(camera, scene.radar or defaults.radar,
                   np.asarray(scene.base_from_camera or defaults.base_from_camera, float),
                   np.asarray(scene.camera_from_radar or defaults.camera_from_radar, float))


def poses(scene: Scene, max_frames: int | None = None) -> list[np.ndarray]:
    """world_from_base of every frame; ``max_frames`` keeps that many, evenly spread."""
    return [from_xy_yaw(*p) for p in _kept(scene, max_frames)[1]]


def _kept(scene: Scene, max_frames: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Which of the trajectory's frames (at its rate_hz) :func:`poses` keeps, and their x, y, yaw."""
    if scene.trajectory is None:
        raise GlassnavError(f"scene '{scene.name}' has no trajectory to drive")
    xyyaw = sample(scene.trajectory)
    keep = np.arange(len(xyyaw))
    if max_frames is not None and len(xyyaw) > max_frames:
        keep = np.linspace(0, len(xyyaw) - 1, max_frames).round().astype(int)
    return keep, xyyaw[keep]


def render_frame(geometry, scene: Scene, rig: Rig, world_from_base: np.ndarray, index: int, lighting=None):
    """(CameraFrame, radar IQ) of one pose; deterministic in (scene.seed, index). ``lighting``: a
    ``sim.camera.LightLevel`` (or name) instead of the scene's, with the same noise draw."""
    rng = np.random.default_rng([scene.seed, index])
    world_from_camera = world_from_base @ rig.base_from_camera
    frame = sim_camera.render(geometry, rig.camera, world_from_camera, lighting or scene.lighting, rng,
                              texture_seed=scene.seed)
    iq = sim_radar.radar_frame(geometry, world_from_camera @ rig.camera_from_radar, rig.radar, rng)
    return frame, iq


def simulate_session(scene: Scene, out_dir: str | os.PathLike, size: tuple[int, int] | None = None,
                     max_frames: int | None = None, progress: bool = False) -> Path:
    """Render ``scene`` along its trajectory into a session folder with ground truth."""
    out = Path(out_dir)
    rig = Rig.for_scene(scene, size)
    geometry = build(scene)
    kept, xyyaw = _kept(scene, max_frames)
    frames = [from_xy_yaw(*p) for p in xyyaw]
    # Stamped at the trajectory's own times: a session thinned by max_frames keeps the scene's speed.
    period_ns = int(round(1e9 / scene.trajectory.rate_hz))
    stamps_ns = [int(k) * period_ns for k in kept]
    from tqdm import tqdm

    with SessionWriter(out, rig.camera, rig.radar, rig.base_from_camera, rig.camera_from_radar) as writer:
        for i, world_from_base in enumerate(tqdm(frames, unit="frame", disable=not progress, leave=False)):
            frame, iq = render_frame(geometry, scene, rig, world_from_base, i)
            writer.add(frame.rgb, frame.depth, iq, world_from_base, stamp_ns=stamps_ns[i], gt_glass=frame.glass_mask)
    write_ground_truth(scene, out / "gt")
    return out


def write_ground_truth(scene: Scene, gt_dir: Path, grid: GridConfig | None = None) -> None:
    gt_dir.mkdir(parents=True, exist_ok=True)
    (gt_dir / "scene.json").write_text(json.dumps(scene.to_dict(), indent=1) + "\n")
    gt = ground_truth_map(scene, grid)
    write_nav2_map(gt, gt_dir / "map.yaml")
    write_keepout_mask(gt, gt_dir / "glass.yaml", background="free")
    save_npz(gt, gt_dir / "map.npz")


def write_png(path: Path, image: np.ndarray) -> None:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise GlassnavError(f"{path}: cannot write image")
