"""Segmentation training data in the reference GlassFormer layout.

```
ROOT/{train,val,test}/images/*.png       RGB (8-bit, written RGB -> BGR by cv2)
ROOT/{train,val,test}/radar_mask/*.png   the binary radar prior, 0 / 255
ROOT/{train,val,test}/gt_masks/*.png     ground-truth glass, 0 / 255
ROOT/{train,val,test}/depth/*.png        16-bit depth (not used here)
ROOT/manifest.json                       optional: one record per frame (split, file, scene, lighting)
```
:class:`SegDataset` returns ``rgb`` (3, H, W) scaled as the model card says, ``radar_mask`` and ``gt``
(1, H, W) in {0, 1}, all at ``size_hw``. Masks are resized with nearest neighbour only, so they stay
binary. Augmentation (training only) moves all three together geometrically and changes only the RGB
photometrically.
"""

from __future__ import annotations

import json
import logging
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from glassnav.errors import InputError
from glassnav.segmenter import network_view, resize_mask, resize_rgb  # the nav loop's resize, so training sees the same

log = logging.getLogger("glassnav")

SPLITS = ("train", "val", "test")
LOW_LIGHT = ("dim", "dark")
MASK_DIRS = ("radar_mask", "gt_masks")


@dataclass
class AugmentConfig:
    """Training augmentation. Probabilities in [0, 1]; intensities act on RGB in [0, 1]."""

    flip_p: float = 0.5
    scale_range: tuple[float, float] = (0.75, 1.25)  # zoom; < 1 shows more (reflected border), > 1 crops
    brightness: float = 0.25       # gain drawn from [1 - b, 1 + b]
    contrast: float = 0.25         # contrast about the image mean, from [1 - c, 1 + c]
    gamma_range: tuple[float, float] = (0.7, 1.4)
    photometric_p: float = 0.8     # chance that brightness / contrast / gamma are applied
    colour_jitter: float = 0.05    # per-channel gain from [1 - j, 1 + j]
    dark_p: float = 0.25           # chance of darkening to a low-light look
    dark_gain_range: tuple[float, float] = (0.08, 0.45)
    noise_p: float = 0.5
    noise_sigma_max: float = 0.02  # Gaussian read noise (fraction of full scale)
    dark_noise_sigma_max: float = 0.04  # extra noise when darkened (gain-up of a real sensor)
    # Chance that a sample's radar prior is emptied (as when the radar finds no reflector), so that a
    # GlassFormer keeps learning glass from RGB alone instead of leaning on the prior; 0: off.
    radar_drop_p: float = 0.0


def read_manifest(root: str | os.PathLike) -> dict[str, Any] | None:
    """ROOT/manifest.json as a dict, or None when the dataset has none."""
    path = Path(root) / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read the manifest ({exc})") from None
    check_manifest(manifest, path)
    return manifest


def check_manifest(manifest: Any, path: Path) -> None:
    """InputError naming ``path`` unless ``manifest`` is an object whose ``frames`` (if any) is a list of
    records, each with a plain ``file`` name in its split's folders and string ``split`` and ``lighting``."""
    if not isinstance(manifest, dict):
        raise InputError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    frames = manifest.get("frames", [])
    if not isinstance(frames, list):
        raise InputError(f"{path}: 'frames' must be a list of frame records, got {type(frames).__name__}")
    for i, record in enumerate(frames):
        if not isinstance(record, dict):
            raise InputError(f"{path}: frames[{i}] must be an object, got {record!r}")
        name = record.get("file")
        if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
            raise InputError(f"{path}: frames[{i}].file must be a plain file name, got {name!r}")
        for key in ("split", "lighting"):
            if key in record and not isinstance(record[key], str):
                raise InputError(f"{path}: frames[{i}].{key} must be a string, got {record[key]!r}")


def list_frames(root: str | os.PathLike, split: str, lighting: tuple[str, ...] | list[str] | None = None,
                manifest: dict[str, Any] | None = None) -> list[str]:
    """File names (``stem.png``) of ``split`` with an image, a radar mask and a ground-truth mask.

    With a manifest the frames are its records of that split (in manifest order), filtered by
    ``lighting`` when given. Without one every image of the split is used; a ``lighting`` filter then
    raises, since nothing says which frame is lit how."""
    root = Path(root)
    if split not in SPLITS:
        raise InputError(f"split: expected one of {SPLITS}, got {split!r}")
    if not root.is_dir():
        raise InputError(f"{root}: no such dataset folder (expected {{train,val,test}}/{{images,radar_mask,gt_masks}})")
    manifest = read_manifest(root) if manifest is None else manifest
    folder = root / split
    if manifest is not None and manifest.get("frames"):
        wanted = set(lighting) if lighting else None
        known = {r.get("lighting") for r in manifest["frames"]}
        if wanted and wanted - known:
            raise InputError(f"lighting: {sorted(wanted - known)} not in {root / 'manifest.json'} (its lightings: "
                             f"{sorted(str(k) for k in known)})")
        names = [r["file"] for r in manifest["frames"] if r.get("split") == split
                 and (wanted is None or r.get("lighting") in wanted)]
    else:
        if lighting:
            raise InputError(f"{root}: a lighting filter needs manifest.json (with per-frame 'lighting')")
        names = sorted(p.name for p in (folder / "images").glob("*.png"))
    whole = [n for n in names if all((folder / d / n).is_file() for d in ("images",) + MASK_DIRS)]
    if manifest is not None and manifest.get("frames") and len(whole) < len(names):
        log.warning("%s: %d of the %d %s frames listed in manifest.json lack an image or a mask and are "
                    "left out", root, len(names) - len(whole), len(names), split)
    return whole


def manifest_summary(root: str | os.PathLike) -> dict[str, Any]:
    """What a model card records about its training data: root, frame counts by split and lighting."""
    manifest = read_manifest(root)
    summary: dict[str, Any] = {"root": str(Path(root).resolve()), "manifest": manifest is not None}
    if manifest is None:
        summary["frames"] = {s: len(list_frames(root, s, manifest={})) for s in SPLITS}
        return summary
    frames = manifest.get("frames", [])
    summary["format"] = manifest.get("format")
    summary["version"] = manifest.get("version")
    summary["frames"] = dict(Counter(r.get("split") for r in frames))
    summary["lighting"] = dict(Counter(r.get("lighting") for r in frames))
    summary["scenes"] = {s: len({r.get("scene") for r in frames if r.get("split") == s}) for s in SPLITS}
    prior = manifest.get("config", {}).get("prior")
    if prior is not None:  # how the radar masks were built: the nav loop's prior should match
        summary["prior"] = prior
    return summary


def read_frame(root: str | os.PathLike, split: str, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame at its stored size: rgb (H, W, 3) uint8 in RGB order, radar mask and gt (H, W) uint8 0/1."""
    folder = Path(root) / split
    bgr = cv2.imread(str(folder / "images" / name), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{folder / 'images' / name}: cannot read image")
    masks = []
    for d in MASK_DIRS:
        m = cv2.imread(str(folder / d / name), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise InputError(f"{folder / d / name}: cannot read mask")
        if m.shape != bgr.shape[:2]:
            raise InputError(f"{folder / d / name}: mask {m.shape} does not match image {bgr.shape[:2]}")
        masks.append((m > (0 if m.max() <= 1 else 127)).astype(np.uint8))  # 0/255, or 0/1 as some datasets store
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), masks[0], masks[1]


def normalise_rgb(rgb01: np.ndarray, card: dict[str, Any]) -> np.ndarray:
    """RGB in [0, 1] (H, W, 3) -> float32 (3, H, W) as the model card asks.

    The card's ``scale`` applies to 8-bit values (1/255 gives [0, 1]); ``mean``/``std`` (when not None)
    are then subtracted / divided per channel, listed in the card's ``rgb_order``."""
    x = rgb01.astype(np.float32) * np.float32(255.0 * float(card.get("scale", 1.0 / 255.0)))
    if card.get("rgb_order", "rgb") == "bgr":
        x = x[..., ::-1]
    mean, std = card.get("mean"), card.get("std")
    if mean is not None:
        x = x - np.asarray(mean, dtype=np.float32)
    if std is not None:
        x = x / np.asarray(std, dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def geometric_augment(rgb: np.ndarray, masks: list[np.ndarray], size_hw: tuple[int, int],
                      rng: np.random.Generator, cfg: AugmentConfig) -> tuple[np.ndarray, list[np.ndarray]]:
    """Flip + random scale-crop + resize to ``size_hw`` in one affine warp, the same for all inputs.

    Zoom s shows a source window of 1/s of the frame at a random offset; for s < 1 the window is
    larger than the frame and the border is mirrored (in the masks too, so labels stay consistent)."""
    src_h, src_w = rgb.shape[:2]
    h, w = size_hw
    s = float(rng.uniform(*cfg.scale_range))
    win_w, win_h = src_w / s, src_h / s
    ox = float(rng.uniform(min(0.0, src_w - win_w), max(0.0, src_w - win_w)))
    oy = float(rng.uniform(min(0.0, src_h - win_h), max(0.0, src_h - win_h)))
    sx, sy = win_w / w, win_h / h
    # destination pixel centre (u + 0.5) -> source pixel centre, optionally mirrored in u
    if rng.random() < cfg.flip_p:
        src_from_dst = np.array([[-sx, 0.0, ox + (w - 0.5) * sx - 0.5], [0.0, sy, oy + 0.5 * sy - 0.5]])
    else:
        src_from_dst = np.array([[sx, 0.0, ox + 0.5 * sx - 0.5], [0.0, sy, oy + 0.5 * sy - 0.5]])
    flags = cv2.WARP_INVERSE_MAP
    border = cv2.BORDER_REFLECT_101
    rgb_out = cv2.warpAffine(rgb, src_from_dst, (w, h), flags=flags | cv2.INTER_LINEAR, borderMode=border)
    masks_out = [cv2.warpAffine(m, src_from_dst, (w, h), flags=flags | cv2.INTER_NEAREST, borderMode=border)
                 for m in masks]
    return rgb_out, masks_out


def photometric_augment(rgb01: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, gamma, colour gains, low-light darkening and sensor noise on RGB in [0, 1]."""
    x = rgb01.astype(np.float32)
    if rng.random() < cfg.photometric_p:
        x = x * np.float32(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness))
        mean = x.mean()
        x = (x - mean) * np.float32(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)) + mean
        x = np.clip(x, 0.0, 1.0) ** np.float32(rng.uniform(*cfg.gamma_range))
    if cfg.colour_jitter > 0:
        x = x * rng.uniform(1 - cfg.colour_jitter, 1 + cfg.colour_jitter, size=3).astype(np.float32)
    sigma = 0.0
    if rng.random() < cfg.dark_p:
        x = x * np.float32(rng.uniform(*cfg.dark_gain_range))
        sigma += float(rng.uniform(0.0, cfg.dark_noise_sigma_max))
    if rng.random() < cfg.noise_p:
        sigma += float(rng.uniform(0.0, cfg.noise_sigma_max))
    if sigma > 0:
        x = x + rng.normal(0.0, sigma, size=x.shape).astype(np.float32)
    return np.clip(x, 0.0, 1.0)


class SegDataset(Dataset):
    """Frames of one split as tensors at ``size_hw`` (H, W).

    Item: ``{"rgb": (3, H, W) float32 per card, "radar_mask": (1, H, W) float32 0/1,
    "gt": (1, H, W) float32 0/1, "index": int}``. ``lighting`` keeps only frames whose manifest
    lighting is listed (e.g. ``LOW_LIGHT``). Augmentation draws from torch's generator, so it follows
    ``torch.manual_seed`` in the main process and the per-worker seeds of a DataLoader."""

    def __init__(self, root: str | os.PathLike, split: str, size_hw: tuple[int, int], augment: bool,
                 card: dict[str, Any], lighting: tuple[str, ...] | list[str] | None = None,
                 augment_config: AugmentConfig | None = None):
        self.root = Path(root)
        if not (self.root / split / "images").is_dir():
            raise InputError(f"{self.root}: no {split}/images folder (expected the reference layout)")
        self.split = split
        self.size_hw = (int(size_hw[0]), int(size_hw[1]))
        self.augment = augment
        self.card = dict(card)
        self.lighting = tuple(lighting) if lighting else None
        self.augment_config = augment_config or AugmentConfig()
        self.files = list_frames(self.root, split, self.lighting)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> dict[str, Any]:
        rgb, radar, gt = read_frame(self.root, self.split, self.files[index])
        # a letterbox card: the frame fills a box of size_hw, zeros around it (in the labels too)
        view = network_view(*rgb.shape[:2], self.card, self.size_hw) if self.card.get("resize") == "letterbox" else None
        if self.augment:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))
            fill = self.size_hw if view is None else view.box[2:]
            rgb, (radar, gt) = geometric_augment(rgb, [radar, gt], fill, rng, self.augment_config)
            rgb01 = photometric_augment(rgb.astype(np.float32) / 255.0, rng, self.augment_config)
            if self.augment_config.radar_drop_p > 0 and rng.random() < self.augment_config.radar_drop_p:
                radar = np.zeros_like(radar)
            if view is not None:
                rgb01, radar, gt = (view.place(x, _as_is) for x in (rgb01, radar, gt))
        elif view is not None:
            rgb01 = view.place(rgb, resize_rgb).astype(np.float32) / 255.0
            radar, gt = view.place(radar, resize_mask), view.place(gt, resize_mask)
        else:
            rgb01 = resize_rgb(rgb, self.size_hw).astype(np.float32) / 255.0
            radar, gt = resize_mask(radar, self.size_hw), resize_mask(gt, self.size_hw)
        return {"rgb": torch.from_numpy(normalise_rgb(rgb01, self.card)),
                "radar_mask": torch.from_numpy(radar.astype(np.float32))[None],
                "gt": torch.from_numpy(gt.astype(np.float32))[None],
                "index": index}


def _as_is(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """The resize of an image that is already ``size_hw``."""
    assert image.shape[:2] == tuple(size_hw)
    return image
