"""Loss, data, training (single process, resume, two-process DDP) and evaluation on a tiny dataset.

The dataset: 14 frames of 48 x 64 px (H x W) written with cv2 in the reference layout, with a
manifest; the model: glassformer_b0_fast at 64 x 64, a few optimizer steps.
"""

import csv
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from glassnav.errors import ConfigError, InputError
from glassnav.model.data import AugmentConfig, SegDataset, list_frames, normalise_rgb
from glassnav.model.losses import BCELovaszLoss, jaccard_increments, lovasz_hinge, lovasz_hinge_flat
from glassnav.model.seg_metrics import SegMetrics

REPO = Path(__file__).resolve().parents[1]
SPLIT_OF = ["train"] * 8 + ["val"] * 2 + ["test"] * 4
LIGHTING_OF = ["daylight", "dark", "indoor", "dim"] * 2 + ["daylight", "dark"] + ["daylight", "dark", "dim", "indoor"]
SIZE = (64, 64)
CARD = {"rgb_order": "rgb", "scale": 1 / 255, "mean": None, "std": None}


def write_dataset(root: Path, manifest: bool = True, n: int = len(SPLIT_OF)) -> Path:
    """Glass: a bright, blue-tinted vertical band at a frame-dependent place over a textured wall; the
    radar prior: the band's columns, widened by 3 px on the left (an imperfect prior)."""
    rng = np.random.default_rng(0)
    records = []
    for i in range(n):
        split, lighting = SPLIT_OF[i], LIGHTING_OF[i]
        for sub in ("images", "radar_mask", "gt_masks", "depth"):
            (root / split / sub).mkdir(parents=True, exist_ok=True)
        gain = 0.25 if lighting in ("dim", "dark") else 1.0
        wall = rng.integers(60, 140, size=(48, 64, 3)).astype(np.float32)
        gt = np.zeros((48, 64), np.uint8)
        x0 = 8 + 5 * i % 40
        gt[:, x0:x0 + 16] = 1
        image = wall.copy()
        image[gt == 1] = image[gt == 1] * 0.5 + np.array([40, 80, 120], np.float32)
        image = np.clip(image * gain, 0, 255).astype(np.uint8)
        radar = np.zeros_like(gt)
        radar[:, max(0, x0 - 3):x0 + 16] = 1
        name = f"frame_{lighting}_{i:05d}.png"
        cv2.imwrite(str(root / split / "images" / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / split / "radar_mask" / name), radar * 255)
        cv2.imwrite(str(root / split / "gt_masks" / name), gt * 255)
        cv2.imwrite(str(root / split / "depth" / name), np.full((48, 64), 2000, np.uint16))
        records.append({"split": split, "file": name, "scene": f"s{i // 2}", "lighting": lighting,
                        "low_light": lighting in ("dim", "dark")})
    if manifest:
        (root / "manifest.json").write_text(json.dumps({"format": "glassnav-dataset", "version": 1,
                                                        "config": {"prior": {"tau_m": 0.8}}, "frames": records}))
    return root


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data"))


def tiny_config(data_root: Path, out: Path, **kw):
    from glassnav.model.train import TrainConfig

    base = dict(data_root=str(data_root), out=str(out), size_hw=SIZE, batch_size=4, epochs=3, max_steps=3,
                warmup_iters=2, num_workers=0, threads=2, progress=False)
    return TrainConfig(**(base | kw))


@pytest.fixture(scope="module")
def trained(data_root, tmp_path_factory):
    from glassnav.model.train import train

    out = tmp_path_factory.mktemp("run")
    return train(tiny_config(data_root, out)), out


# --- loss ----------------------------------------------------------------------------------------------

def _jaccard_loss(wrong: set[int], glass: set[int]) -> float:
    """Delta(M) = |M| / |G u M|, 0 for no mistakes."""
    return len(wrong) / len(glass | wrong) if wrong else 0.0


def test_lovasz_hinge_equals_brute_force_extension():
    logits = torch.tensor([0.3, -1.2, 2.0, 0.1, -0.4, 0.9], dtype=torch.float64)
    gt = torch.tensor([1, 0, 1, 0, 1, 1], dtype=torch.float64)
    glass = {i for i in range(6) if gt[i] == 1}
    m = torch.relu(1 - logits * (2 * gt - 1)).tolist()
    # (a) Lovasz extension as an integral over level sets: int_0^inf Delta({i: m_i >= t}) dt
    levels = sorted(set(m) | {0.0}, reverse=True)
    integral = sum((hi - lo) * _jaccard_loss({i for i in range(6) if m[i] >= hi}, glass)
                   for hi, lo in zip(levels, levels[1:]))
    # (b) Delta is submodular, so its extension is the largest greedy sum over all 720 orders
    best = max(sum(m[p[k]] * (_jaccard_loss(set(p[:k + 1]), glass) - _jaccard_loss(set(p[:k]), glass))
                   for k in range(6)) for p in itertools.permutations(range(6)))
    ours = float(lovasz_hinge_flat(logits, gt))
    assert ours == pytest.approx(integral, abs=1e-12)
    assert ours == pytest.approx(best, abs=1e-12)
    assert ours == pytest.approx(0.675, abs=1e-12)


def test_lovasz_hinge_on_binary_errors_is_the_jaccard_loss():
    # logit 0 gives hinge error 1, logit = sign gives 0: mistakes M = {0, 2}, glass G = {0, 1}
    logits = torch.tensor([[0.0, 1.0, 0.0, -1.0]])
    gt = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    assert float(lovasz_hinge(logits, gt)) == pytest.approx(2 / 3)
    assert jaccard_increments(torch.tensor([1.0, 0.0, 1.0, 0.0])).sum() == pytest.approx(1.0)  # Delta(all)


def test_loss_is_bce_plus_per_image_lovasz():
    torch.manual_seed(0)
    logits = torch.randn(3, 1, 5, 7)
    gt = (torch.rand(3, 1, 5, 7) > 0.5).float()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, gt)
    per_image = [float(lovasz_hinge_flat(logits[i].flatten(), gt[i].flatten())) for i in range(3)]
    assert float(BCELovaszLoss()(logits, gt)) == pytest.approx(float(bce) + np.mean(per_image), rel=1e-6)


# --- data ----------------------------------------------------------------------------------------------

def test_dataset_items_and_lighting_filter(data_root, tmp_path):
    ds = SegDataset(data_root, "train", SIZE, augment=False, card=CARD)
    item = ds[0]
    assert len(ds) == 8 and item["rgb"].shape == (3, 64, 64) and item["gt"].shape == (1, 64, 64)
    assert 0.0 <= float(item["rgb"].min()) and float(item["rgb"].max()) <= 1.0
    assert set(torch.unique(item["radar_mask"]).tolist()) == {0.0, 1.0}
    assert set(torch.unique(item["gt"]).tolist()) == {0.0, 1.0}
    low = SegDataset(data_root, "test", SIZE, False, CARD, lighting=("dim", "dark"))
    assert sorted(low.files) == ["frame_dark_00011.png", "frame_dim_00012.png"]
    with pytest.raises(InputError, match=r"lighting: \['purple'\] not in .*manifest.json \(its lightings: \['dark'"):
        list_frames(data_root, "train", lighting=("dark", "purple"))
    with pytest.raises(InputError, match="nosuch: no such dataset folder"):
        list_frames(tmp_path / "nosuch", "test")
    bare = write_dataset(tmp_path / "bare", manifest=False)
    assert len(list_frames(bare, "test")) == 4
    with pytest.raises(Exception, match="manifest"):
        list_frames(bare, "test", lighting=("dark",))


def test_a_letterbox_card_trains_on_padded_frames(data_root):
    """48 x 64 frames into 64 x 64: the frame at rows 8..55 as it is, zeros above and below in the image,
    the prior and the labels, with and without augmentation."""
    box = {**CARD, "resize": "letterbox"}
    plain = SegDataset(data_root, "train", (48, 64), augment=False, card=CARD)[0]
    item = SegDataset(data_root, "train", SIZE, augment=False, card=box)[0]
    for key in ("rgb", "radar_mask", "gt"):
        assert item[key].shape[1:] == SIZE
        assert torch.equal(item[key][:, 8:56], plain[key])
        assert item[key][:, :8].abs().max() == 0 and item[key][:, 56:].abs().max() == 0
    torch.manual_seed(0)
    augmented = SegDataset(data_root, "train", SIZE, augment=True, card=box)
    for i in range(4):
        sample = augmented[i]
        assert all(sample[k][:, :8].abs().max() == 0 and sample[k][:, 56:].abs().max() == 0
                   for k in ("rgb", "radar_mask", "gt"))
        assert sample["rgb"][:, 8:56].abs().max() > 0


def test_augmentation_moves_image_and_masks_together(data_root, tmp_path):
    # a frame whose red channel is the glass mask: after geometry-only augmentation, red must still
    # sit on gt == 1 (up to resampling at the edges)
    for sub in ("images", "radar_mask", "gt_masks"):
        (tmp_path / "train" / sub).mkdir(parents=True)
    gt = np.zeros((48, 64), np.uint8)
    gt[10:30, 5:25] = 1
    gt[35:45, 40:60] = 1
    image = np.zeros((48, 64, 3), np.uint8)
    image[..., 2] = gt * 255  # BGR on disk: red last
    cv2.imwrite(str(tmp_path / "train" / "images" / "a.png"), image)
    cv2.imwrite(str(tmp_path / "train" / "gt_masks" / "a.png"), gt * 255)
    cv2.imwrite(str(tmp_path / "train" / "radar_mask" / "a.png"), gt * 255)
    geometric = AugmentConfig(photometric_p=0, colour_jitter=0, dark_p=0, noise_p=0)
    ds = SegDataset(tmp_path, "train", SIZE, augment=True, card=CARD, augment_config=geometric)
    torch.manual_seed(0)
    glass_fractions = set()
    for _ in range(8):
        item = ds[0]
        red, gt_t = item["rgb"][0] > 0.5, item["gt"][0] > 0.5
        assert set(torch.unique(item["gt"]).tolist()) <= {0.0, 1.0}
        assert torch.equal(item["radar_mask"], item["gt"])
        assert float((red == gt_t).float().mean()) > 0.97
        glass_fractions.add(round(float(gt_t.float().mean()), 3))
    assert len(glass_fractions) > 4  # the crops differ
    # the full augmentation keeps values in range on real-looking frames
    full = SegDataset(data_root, "train", SIZE, augment=True, card=CARD)
    x = full[0]["rgb"]
    assert x.shape == (3, 64, 64) and 0.0 <= float(x.min()) and float(x.max()) <= 1.0


def test_radar_drop_empties_the_prior_of_about_that_share_of_samples(data_root):
    from glassnav.model.train import TrainConfig

    torch.manual_seed(0)
    ds = SegDataset(data_root, "train", SIZE, augment=True, card=CARD, augment_config=AugmentConfig(radar_drop_p=0.5))
    empty = [float(ds[i % len(ds)]["radar_mask"].sum()) == 0 for i in range(200)]
    assert 0.35 < np.mean(empty) < 0.65  # every frame of this dataset has a prior to begin with
    kept = SegDataset(data_root, "train", SIZE, augment=True, card=CARD)
    assert all(float(kept[i]["radar_mask"].sum()) > 0 for i in range(len(kept)))
    with pytest.raises(Exception, match="radar_drop_p"):
        TrainConfig(data_root=str(data_root), radar_drop_p=1.5).validate()


def test_normalisation_follows_the_card():
    rgb01 = np.zeros((2, 2, 3), np.float32)
    rgb01[..., 0] = 1.0  # pure red
    bgr = normalise_rgb(rgb01, {"rgb_order": "bgr", "scale": 1 / 255, "mean": None, "std": None})
    assert bgr[2].min() == 1.0 and bgr[0].max() == 0.0
    norm = normalise_rgb(rgb01, {"rgb_order": "rgb", "scale": 1.0, "mean": [100.0, 0.0, 0.0], "std": [5.0, 1.0, 1.0]})
    assert norm[0, 0, 0] == pytest.approx((255 - 100) / 5)


# --- training ------------------------------------------------------------------------------------------

def test_lr_schedule():
    from glassnav.model.train import lr_factor

    assert lr_factor(0, 10, 100, 1.0) == pytest.approx(0.1)
    assert lr_factor(9, 10, 100, 1.0) == pytest.approx(0.91)   # warm-up done, capped by the decay
    assert lr_factor(50, 10, 100, 1.0) == pytest.approx(0.5)
    assert lr_factor(50, 10, 100, 2.0) == pytest.approx(0.25)
    assert lr_factor(100, 10, 100, 1.0) == 0.0


def test_overfits_a_fixed_batch(data_root):
    from glassnav.model import create_model
    from glassnav.model.train import param_groups, train_step

    torch.manual_seed(0)
    model = create_model("glassformer_b0_fast")
    ds = SegDataset(data_root, "train", SIZE, augment=False, card=model.default_card)
    batch = torch.utils.data.default_collate([ds[i] for i in range(4)])
    optimizer = torch.optim.AdamW(param_groups(model, 0.01), lr=1e-3)
    criterion = BCELovaszLoss()
    losses = [train_step(model, batch, optimizer, criterion, torch.device("cpu")) for _ in range(30)]
    assert losses[-1] < 0.7 * losses[0], losses
    model.eval()
    with torch.no_grad():
        prob = torch.sigmoid(model(batch["rgb"], batch["radar_mask"]))
    metrics = SegMetrics()
    metrics.update(prob, batch["gt"])
    assert metrics.compute()["iou"] > 0.6


def test_train_writes_best_card_log_and_config(trained):
    from glassnav.model import load_card, load_model

    result, out = trained
    assert result["steps"] == 3 and result["epochs"] == 2 and result["world_size"] == 1
    for name in ("best.safetensors", "last.pt", "config.json", "log.csv"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [(r["epoch"], r["step"]) for r in rows] == [("1", "2"), ("2", "3")]
    assert all(r["val_iou"] != "" and float(r["loss"]) > 0 for r in rows)
    assert list(rows[0]) == ["epoch", "step", "loss", "val_iou", "lr", "seconds"]
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["size_hw"] == [64, 64] and config["run"]["world_size"] == 1
    assert config["run"]["data"]["frames"] == {"train": 8, "val": 2, "test": 4}
    card = load_card(out / "best.safetensors")
    assert card["variant"] == "glassformer_b0_fast" and card["input_size"] == [64, 64]
    assert card["training"]["config"]["max_steps"] == 3
    assert card["training"]["best_val"]["iou"] == pytest.approx(result["best_val_iou"])
    assert card["training"]["data"]["manifest"] is True
    assert card["training"]["data"]["prior"] == {"tau_m": 0.8}  # the prior the nav loop should build
    model = load_model(out / "best.safetensors")
    assert model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 1, 64, 64)).shape == (1, 1, 64, 64)
    state = torch.load(out / "last.pt", weights_only=True)
    assert (state["epoch"], state["step"]) == (2, 3)


def test_resume_continues_from_the_saved_step(data_root, trained, tmp_path):
    from glassnav.model.train import train

    _, out = trained
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    before = torch.load(copy / "last.pt", weights_only=True)
    result = train(tiny_config(data_root, copy, resume=True, max_steps=5))
    assert result["steps"] == 5 and result["epochs"] == 3
    rows = list(csv.DictReader(open(copy / "log.csv")))
    assert [(r["epoch"], r["step"]) for r in rows] == [("1", "2"), ("2", "3"), ("3", "5")]
    after = torch.load(copy / "last.pt", weights_only=True)
    assert after["step"] == 5 and after["scheduler"]["last_epoch"] == 5
    assert before["optimizer"]["state"][0]["step"] == 3 and after["optimizer"]["state"][0]["step"] == 5
    assert json.loads((copy / "config.json").read_text())["run"]["resumed_from_step"] == 3


def test_two_process_ddp_on_cpu(data_root, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
           "-m", "glassnav.model.train", str(data_root), "--out", str(out), "--size", "64x64",
           "--batch-size", "2", "--max-steps", "2", "--num-workers", "0", "--threads", "1", "--no-progress"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in ("best.safetensors", "last.pt", "config.json", "log.csv"):
        assert (out / name).is_file(), name
    run = json.loads((out / "config.json").read_text())["run"]
    assert run["world_size"] == 2 and run["backend"] == "gloo"
    first, second = run["samples_first_epoch"]
    assert len(first) == len(second) == 4           # 8 frames, 2 ranks, 2 steps of 2
    assert not set(first) & set(second) and set(first) | set(second) == set(range(8))
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert rows[-1]["step"] == "2"


# --- evaluation ----------------------------------------------------------------------------------------

def test_evaluate_table_and_files(data_root, trained, tmp_path):
    import argparse

    from glassnav.model import create_model
    from glassnav.model import evaluate as ev

    _, run_dir = trained
    rgb_only = create_model("segformer_rgb_b0_fast")
    rgb_only.default_card = rgb_only.default_card | {"input_size": [64, 64]}
    models = {"glassformer": str(run_dir / "best.safetensors"), "segformer_rgb": rgb_only,
              "radar_overlay": "radar_overlay"}
    report = ev.evaluate(data_root, models, out=tmp_path / "eval")
    assert report["frames"] == {"mixed": 4, "low_light": 2}
    rows = [line for line in report["table"].splitlines()[2:] if line.startswith("|")]
    assert len(rows) == 6
    assert {r.split("|")[2].strip() for r in rows} == {"glassformer", "segformer_rgb", "radar_overlay"}
    # the overlay's numbers straight from the masks: radar = gt widened by 3 px on the left
    overlay = report["metrics"]["mixed"]["radar_overlay"]
    assert (overlay["fn"], overlay["n_images"]) == (0, 4)
    assert overlay["iou"] == pytest.approx(overlay["tp"] / (overlay["tp"] + overlay["fp"]))
    tp = sum(int((cv2.imread(str(p), 0) > 0).sum()) for p in (data_root / "test" / "gt_masks").glob("*.png"))
    assert overlay["tp"] == tp and overlay["recall"] == 1.0
    low = report["metrics"]["low_light"]["radar_overlay"]
    assert low["n_images"] == 2 and 0 < low["tp"] < overlay["tp"]
    per_lighting = ev.evaluate(data_root, {"radar_overlay": "radar_overlay"}, splits=("dim", "dark"))
    assert per_lighting["frames"] == {"dim": 1, "dark": 1}
    assert sum(per_lighting["metrics"][x]["radar_overlay"]["tp"] for x in ("dim", "dark")) == low["tp"]
    md = (tmp_path / "eval" / "results.md").read_text()
    assert "F-beta" in md and "dataset-level IoU" in md and "low_light" in md
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["metrics"]["mixed"]["glassformer"]["n_images"] == 4
    assert saved["setup"]["models"]["glassformer"]["card"]["input_size"] == [64, 64]
    # the command-line entry point
    parser = argparse.ArgumentParser()
    ev.add_arguments(parser)
    args = parser.parse_args([str(data_root), "--model", f"gf={run_dir / 'best.safetensors'}",
                              "--out", str(tmp_path / "cli"), "--no-progress"])
    assert ev.run(args) == 0
    assert json.loads((tmp_path / "cli" / "results.json").read_text())["metrics"]["mixed"].keys() == {"gf", "radar_overlay"}


def test_evaluate_with_an_empty_prior_takes_the_radar_away(data_root, tmp_path):
    from glassnav.model import evaluate as ev

    class PriorEcho(torch.nn.Module):
        """Logits that are the radar prior itself: the overlay's score with it, nothing without."""

        default_card = {"input_size": [48, 64], "rgb_order": "rgb", "scale": 1 / 255, "mean": None, "std": None,
                        "radar": True}

        def forward(self, rgb, radar_mask):
            return 20.0 * (radar_mask - 0.5)

    models = {"echo": PriorEcho(), "radar_overlay": "radar_overlay"}
    given = ev.evaluate(data_root, models)["metrics"]["mixed"]
    assert given["echo"]["tp"] == given["radar_overlay"]["tp"] > 0
    ablated = ev.evaluate(data_root, models, empty_prior=True, out=tmp_path / "eval")
    assert ablated["metrics"]["mixed"]["echo"]["tp"] == 0
    assert ablated["metrics"]["mixed"]["radar_overlay"]["tp"] == given["radar_overlay"]["tp"]
    assert ablated["setup"]["empty_prior"] is True
    assert "EMPTY radar prior" in (tmp_path / "eval" / "results.md").read_text()


def test_evaluate_by_what_the_prior_says(data_root, tmp_path):
    from glassnav.model import evaluate as ev

    root = tmp_path / "data"
    shutil.copytree(data_root, root)
    test = sorted((root / "test" / "radar_mask").glob("*.png"))  # dark, daylight, dim, indoor
    cv2.imwrite(str(test[0]), np.zeros((48, 64), np.uint8))  # no echo
    gt = cv2.imread(str(root / "test" / "gt_masks" / test[1].name), 0) > 0
    cv2.imwrite(str(test[1]), (~gt).astype(np.uint8) * 255)  # an echo all off the glass
    subsets = ("prior_on_glass", "false_prior", "no_prior", "false_prior:low_light", "no_prior:low_light")
    report = ev.evaluate(root, {"radar_overlay": "radar_overlay"}, splits=subsets, out=tmp_path / "ev")
    names = [p.name for p in test]
    assert ev.prior_category(np.zeros((2, 2)), np.ones((2, 2))) == "no_prior"
    assert names[0].startswith("frame_dark") and names[1].startswith("frame_daylight")
    assert report["frames"] == {"prior_on_glass": 2, "false_prior": 1, "no_prior": 1,
                                "false_prior:low_light": 0, "no_prior:low_light": 1}
    assert report["metrics"]["false_prior"]["radar_overlay"]["tp"] == 0
    # a subset without frames scores nothing (NaN), and results.json says null: strict JSON
    empty = json.loads((tmp_path / "ev" / "results.json").read_text(),
                       parse_constant=lambda c: pytest.fail(f"results.json holds {c}"))
    assert empty["metrics"]["false_prior:low_light"]["radar_overlay"]["iou"] is None
    assert math.isnan(report["metrics"]["false_prior:low_light"]["radar_overlay"]["f1"])
    with pytest.raises(Exception, match="unknown subset"):
        ev.evaluate(root, {"radar_overlay": "radar_overlay"}, splits=("false_prior:nowhere",))


def test_glassformer_starts_from_rgb_only_weights_with_fresh_radar_attention(tmp_path):
    from glassnav.errors import ModelError
    from glassnav.model import create_model, save_model
    from glassnav.model.train import init_weights

    torch.manual_seed(0)
    rgb = create_model("segformer_rgb_b0_fast")
    save_model(rgb, tmp_path / "rgb.safetensors")
    gf = create_model("glassformer_b0_fast")
    fresh = {k: v.clone() for k, v in gf.state_dict().items() if k.startswith("radar_attn.")}
    assert init_weights(gf, tmp_path / "rgb.safetensors") == ["radar_attn.2", "radar_attn.3"]
    state = gf.state_dict()
    assert all(torch.equal(state[k], v) for k, v in rgb.state_dict().items())
    assert all(torch.equal(state[k], v) for k, v in fresh.items())
    save_model(gf, tmp_path / "gf.safetensors")
    with pytest.raises(ModelError, match="unexpected key"):  # the other way round would drop RadarAttention
        init_weights(create_model("segformer_rgb_b0_fast"), tmp_path / "gf.safetensors")
    with pytest.raises(ModelError, match="shape mismatch"):  # another encoder is not a start
        init_weights(create_model("glassformer_b1"), tmp_path / "rgb.safetensors")


@pytest.mark.parametrize("variant", ["glassformer_b0_fast", "segformer_rgb_b0_fast", "glassformer_b0"])
def test_imagenet_encoder_files_start_any_variant(tmp_path, variant):
    """`glassnav train --init mit_b0.pth`: the encoder from the file, the decoder (and RadarAttention) fresh."""
    from glassnav.model import create_model
    from glassnav.model.keys import hf4_to_nvlabs
    from glassnav.model.train import init_weights

    torch.manual_seed(1)
    source = create_model("glassformer_b0").encoder.state_dict()
    nvlabs = {**hf4_to_nvlabs(source), "head.weight": torch.randn(1000, 256), "head.bias": torch.randn(1000)}
    torch.save(nvlabs, tmp_path / "mit_b0.pth")  # as NVlabs publishes ImageNet weights, classifier included
    model = create_model(variant)
    decoder_before = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("encoder.")}
    fresh = init_weights(model, tmp_path / "mit_b0.pth")
    assert fresh == (["fuse", "head", "mlps"] + (["radar_attn.2", "radar_attn.3"] if "glassformer" in variant else []))
    state = model.state_dict()
    assert all(torch.equal(state[f"encoder.{k}"], v) for k, v in source.items())
    assert all(torch.equal(state[k], v) for k, v in decoder_before.items())


# --- checkpoints, configs and manifests that cannot be used --------------------------------------------

def test_a_failed_save_keeps_the_last_checkpoint_to_resume_from(data_root, tmp_path, monkeypatch):
    from glassnav.model import train as tr

    real_save, calls = torch.save, []

    def save_then_die(obj, f, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # the second epoch's last.pt: half written, then the disk is gone
            (f.write(b"torn") if hasattr(f, "write") else open(f, "wb").write(b"torn"))
            raise OSError(28, "No space left on device")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(tr.torch, "save", save_then_die)
    out = tmp_path / "run"
    with pytest.raises(OSError):
        tr.train(tiny_config(data_root, out))
    monkeypatch.setattr(tr.torch, "save", real_save)
    assert torch.load(out / "last.pt", weights_only=True)["step"] == 2  # the first epoch's, whole
    result = tr.train(tiny_config(data_root, out, resume=True))
    assert result["steps"] == 3


def test_resume_from_an_unusable_last_pt_names_the_file(data_root, trained, tmp_path):
    from glassnav.errors import CheckpointError
    from glassnav.model.train import train

    _, out = trained
    other = tmp_path / "other"
    shutil.copytree(out, other)
    with pytest.raises(CheckpointError, match=r"last\.pt: saved by a run of another model \('glassformer_b0_fast'\)"):
        train(tiny_config(data_root, other, resume=True, model="segformer_rgb_b0_fast"))
    (other / "last.pt").write_bytes((other / "last.pt").read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"last\.pt: not a readable training checkpoint"):
        train(tiny_config(data_root, other, resume=True))


def test_train_config_names_a_value_of_the_wrong_kind():
    from glassnav.model.train import TrainConfig

    base = {"data_root": "data"}
    for field, value in [("epochs", "3"), ("lr", None), ("size_hw", 64), ("train_lighting", "dark"),
                         ("batch_size", 2.5), ("warmup_iters", 1.5), ("resume", "yes"), ("num_workers", -1)]:
        with pytest.raises(ConfigError, match=f"train.{field}"):
            TrainConfig.from_dict(base | {field: value})
    cfg = TrainConfig.from_dict(base | {"size_hw": [64, 96], "train_lighting": ["dark"]})
    assert cfg.size_hw == (64, 96) and cfg.train_lighting == ("dark",)


def test_a_malformed_manifest_is_named(data_root, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(data_root, root)
    good = json.loads((root / "manifest.json").read_text())
    for manifest, what in [([], "expected a JSON object"), (good | {"frames": {}}, "'frames' must be a list"),
                           (good | {"frames": [{"split": "test"}]}, r"frames\[0\].file must be a plain file name"),
                           (good | {"frames": [{"split": "test", "file": 5}]}, "file must be a plain"),
                           (good | {"frames": [{"split": "test", "file": "../x.png"}]}, "file must be a plain"),
                           (good | {"frames": [{"split": 1, "file": "x.png"}]}, r"frames\[0\].split must be a string")]:
        (root / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(InputError, match=what):
            list_frames(root, "test")


def _broadcast_worker(rank: int, port: int, out: str) -> None:
    import torch.distributed as dist

    from glassnav.model.train import _broadcast_buffers, _Dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    bn = torch.nn.BatchNorm1d(3)
    bn.running_mean.fill_(float(rank + 1))  # each rank's own last batch
    _broadcast_buffers(bn, _Dist(rank=rank, world=2))
    torch.save(bn.running_mean.clone(), f"{out}/rank{rank}.pt")
    dist.destroy_process_group()


def test_ranks_validate_with_rank_0s_batchnorm_statistics(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_broadcast_worker, args=(port, str(tmp_path)), nprocs=2)
    for rank in (0, 1):
        assert torch.load(tmp_path / f"rank{rank}.pt", weights_only=True).tolist() == [1.0, 1.0, 1.0]


def test_masks_stored_as_0_1_read_as_glass_and_missing_frames_are_named(data_root, tmp_path, caplog):
    from glassnav.model.data import read_frame

    root = tmp_path / "data"
    shutil.copytree(data_root, root)
    name = sorted((root / "test" / "gt_masks").glob("*.png"))[0].name
    _, _, gt = read_frame(root, "test", name)
    assert gt.any()
    cv2.imwrite(str(root / "test" / "gt_masks" / name), gt)  # 0/1 instead of 0/255
    assert np.array_equal(read_frame(root, "test", name)[2], gt)
    (root / "test" / "radar_mask" / name).unlink()
    with caplog.at_level("WARNING", logger="glassnav"):
        frames = list_frames(root, "test")
    assert name not in frames and len(frames) == 3
    assert "1 of the 4 test frames listed in manifest.json lack an image or a mask" in caplog.text
