"""The examples run and do what they say (small inputs)."""

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from glassnav.config import PriorConfig
from glassnav.sim import library
from glassnav.sim.dataset import simulate_dataset
from glassnav.sim.simulate import simulate_session

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _example(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_nav_loop_builds_maps_and_skips_a_broken_frame(tmp_path):
    session = simulate_session(library.builtin("glass_door_corridor"), tmp_path / "s", size=(160, 120), max_frames=8)
    (session / "rgb" / "000003.png").write_bytes(b"not a png")
    summary = _example("nav_loop").main([str(session), "--model", "none", "--out", str(tmp_path / "maps"),
                                         "--publish-every", "2"])
    assert summary["frames"] == 7
    assert [index for index, _ in summary["skipped"]] == [3]
    assert summary["occupied_cells"] > 0
    assert (tmp_path / "maps" / "map.yaml").is_file() and (tmp_path / "maps" / "glass_mask.pgm").is_file()
    for png in (session / "rgb").glob("*.png"):  # nothing usable at all: still a clean summary
        png.write_bytes(b"not a png")
    empty = _example("nav_loop").main([str(session), "--model", "none", "--out", str(tmp_path / "none")])
    assert empty["frames"] == 0 and len(empty["skipped"]) == 8 and empty["median_update_ms"] is None


def test_darkness_sweep_rerenders_darker_frames_and_keeps_the_prior(tmp_path):
    scenes = [library.generate(s) for s in range(3)]
    root = simulate_dataset(tmp_path / "d", scenes, frames_per_scene=2, lightings=("daylight", "dark"), size=(96, 72))
    sweep = _example("darkness_sweep")
    rows = sweep.main([str(root), "--factors", "1,10", "--model", "radar_overlay", "--out", str(tmp_path / "sweep")])
    same = tmp_path / "sweep" / "x1" / "test" / "images"
    names = sorted(p.name for p in same.glob("*.png"))
    assert names and all("_dark_" in n for n in names)
    for name in names:  # factor 1 is the dataset's own dark frame, noise draw included
        assert np.array_equal(cv2.imread(str(same / name)), cv2.imread(str(root / "test" / "images" / name)))
    assert rows[10.0]["mean_dn"] > 1.5 * rows[1.0]["mean_dn"]
    assert rows[10.0]["radar_overlay"] == rows[1.0]["radar_overlay"]  # the radar does not depend on light
    assert "| 10 |" in (tmp_path / "sweep" / "results.md").read_text()


def test_darkness_sweep_rerenders_facing_views_at_their_poses(tmp_path):
    scenes = [library.generate(s) for s in range(3)]
    root = simulate_dataset(tmp_path / "f", scenes, frames_per_scene=2, lightings=("dark",), size=(96, 72),
                            views="facing", splits=("test",))
    _example("darkness_sweep").main([str(root), "--factors", "1", "--model", "radar_overlay",
                                     "--out", str(tmp_path / "sweep")])
    same = tmp_path / "sweep" / "x1" / "test" / "images"
    names = sorted(p.name for p in same.glob("*.png"))
    assert len(names) == 2
    for name in names:
        assert np.array_equal(cv2.imread(str(same / name)), cv2.imread(str(root / "test" / "images" / name)))


def test_prior_quality_rebuilds_the_stored_prior_and_tau_only_shrinks_it(tmp_path):
    scenes = [library.generate(s) for s in range(4)]
    root = simulate_dataset(tmp_path / "d", scenes, frames_per_scene=3, lightings=("daylight",), size=(96, 72))
    own = PriorConfig().tau_m  # the dataset's masks are built at the default tau
    rows = _example("prior_quality").main([str(root), "--split", "train", "--taus", f"{own},{own + 0.9}"])
    tp = fp = fn = 0
    for mask in (root / "train" / "radar_mask").glob("*.png"):
        prior = cv2.imread(str(mask), 0) > 0
        gt = cv2.imread(str(root / "train" / "gt_masks" / mask.name), 0) > 0
        tp, fp, fn = tp + (prior & gt).sum(), fp + (prior & ~gt).sum(), fn + (~prior & gt).sum()
    assert tp > 0
    assert rows[0]["iou"] == tp / (tp + fp + fn)
    assert rows[1]["recall"] <= rows[0]["recall"] and rows[1]["prior_frames"] <= rows[0]["prior_frames"]

    rebuilt = tmp_path / "rebuilt"
    _example("prior_quality").main([str(root), "--rebuild", str(rebuilt), "--tau", str(own)])
    for mask in (root / "train" / "radar_mask").glob("*.png"):  # the same tau gives the same masks
        assert np.array_equal(cv2.imread(str(mask), 0), cv2.imread(str(rebuilt / "train" / "radar_mask" / mask.name), 0))
    assert (rebuilt / "train" / "images").is_symlink() and (rebuilt / "manifest.json").is_file()

    # dropping the reflector's own surface only removes candidates, and the manifest says which prior it holds
    plain, stepped = tmp_path / "plain", tmp_path / "stepped"
    _example("prior_quality").main([str(root), "--rebuild", str(plain), "--tau", str(own), "--surface-step", "off"])
    _example("prior_quality").main([str(root), "--rebuild", str(stepped), "--tau", str(own), "--surface-step", "0.05"])
    dropped = 0
    for mask in (root / "train" / "radar_mask").glob("*.png"):
        before, after = (cv2.imread(str(r / "train" / "radar_mask" / mask.name), 0) > 0 for r in (plain, stepped))
        assert not (after & ~before).any()
        dropped += int((before & ~after).sum())
    assert dropped > 0
    for folder, step in ((plain, None), (stepped, 0.05)):
        assert json.loads((folder / "manifest.json").read_text())["config"]["prior"]["surface_step_rel"] == step


def test_prior_quality_scores_a_facing_dataset_at_its_own_poses(tmp_path):
    """At tau as stored, the example's figures are those of the stored masks: it re-renders the
    poses the dataset was rendered at (views facing the glass, not the trajectory)."""
    root = simulate_dataset(tmp_path / "f", [library.generate(3)], frames_per_scene=3, lightings=("daylight",),
                            size=(96, 72), views="facing")
    rows = _example("prior_quality").main([str(root), "--split", "train", "--taus", str(PriorConfig().tau_m)])
    tp = fp = fn = 0
    for mask in (root / "train" / "radar_mask").glob("*.png"):
        prior = cv2.imread(str(mask), 0) > 0
        gt = cv2.imread(str(root / "train" / "gt_masks" / mask.name), 0) > 0
        tp, fp, fn = tp + (prior & gt).sum(), fp + (prior & ~gt).sum(), fn + (~prior & gt).sum()
    assert tp > 0 and rows[0]["iou"] == tp / (tp + fp + fn)


def test_beam_errors_split_every_glass_pixel_between_beam_and_outside(tmp_path):
    import torch

    from glassnav.model import create_model, save_model
    from glassnav.model.evaluate import prior_category

    scenes = [library.generate(s) for s in range(4)]
    root = simulate_dataset(tmp_path / "d", scenes, frames_per_scene=2, lightings=("daylight",), size=(96, 72))
    torch.manual_seed(0)
    model = create_model("glassformer_b0_fast")
    save_model(model, tmp_path / "gf.safetensors", {**model.default_card, "input_size": [64, 96]})
    rows = _example("beam_errors").main([str(root), "--split", "train", "--model", f"gf={tmp_path / 'gf.safetensors'}",
                                         "--threads", "1"])
    glass, n = {}, {}
    for mask in (root / "train" / "gt_masks").glob("*.png"):
        gt = cv2.imread(str(mask), 0)
        kind = prior_category(cv2.imread(str(root / "train" / "radar_mask" / mask.name), 0), gt)
        glass[kind] = glass.get(kind, 0) + int((gt > 0).sum())
        n[kind] = n.get(kind, 0) + 1
    by_kind = {}
    for r in rows:
        kind = r["frames"].split(",")[0]
        by_kind[kind] = by_kind.get(kind, 0) + r["glass_px"]
        assert r["tp"] + r["fn"] == r["glass_px"] and 0 <= r["iou"] <= 1
    assert by_kind == glass and sum(n.values()) == len(list((root / "train" / "images").glob("*.png")))
    assert {r["where"] for r in rows} == {"beam", "outside"}
    bounds = _example("beam_errors").beam_bounds(rows)["gf"]
    tp = sum(r["tp"] for r in rows)
    assert bounds["iou"] == tp / sum(r["tp"] + r["fp"] + r["fn"] for r in rows)
    beam_glass = sum(r["glass_px"] for r in rows if r["where"] == "beam")
    assert bounds["beam_share"] == beam_glass / sum(r["glass_px"] for r in rows)
    assert bounds["iou"] <= bounds["perfect_beam_iou"] <= 1
    # a lighting the dataset does not hold keeps no frame
    assert _example("beam_errors").main([str(root), "--split", "train", "--subset", "dark",
                                         "--model", f"gf={tmp_path / 'gf.safetensors'}", "--threads", "1"]) == []


def test_against_transformers_matches_its_segformer():
    """Runs where transformers is installed (not a glassnav dependency); skipped elsewhere."""
    pytest.importorskip("transformers")
    rows = _example("against_transformers").compare("b0", [(1, 3, 64, 96)])
    assert rows[0]["variant"] == "segformer_hf_b0"
    assert rows[0]["max_abs_diff"] <= 1e-5 * rows[0]["max_abs_logit"]


def test_generator_limits_counts_what_it_says():
    from glassnav.sim.scene import Box, Glass

    limits = _example("generator_limits")
    assert limits._crosses((0, 0), (2, 0), (1, -1), (1, 1)) and not limits._crosses((0, 0), (2, 0), (3, -1), (3, 1))
    box = Box(center=(1.0, 0.0), size=(0.5, 0.5, 1.0), yaw_deg=45.0)
    assert list(limits._inside_box(np.array([[1.0, 0.0], [1.3, 0.0], [0.0, 0.0]]), box)) == [True, True, False]
    mirror = Glass((3.0, 0.0), (3.0, 2.0), 0.3, 1.9, "mirror")
    assert limits._overlap_in_plane(mirror, Glass((3.0, 1.5), (3.0, 4.0), 0.9, 2.0, "window"))
    assert not limits._overlap_in_plane(mirror, Glass((3.0, 2.5), (3.0, 4.0)))  # beside it
    assert not limits._overlap_in_plane(mirror, Glass((3.1, 0.0), (3.1, 2.0)))  # another plane
    counts = limits.count(range(3))
    assert counts["scenes"] == 3 and counts["poses"] == sum(len(limits.sample(limits.generate(s).trajectory))
                                                             for s in range(3))
