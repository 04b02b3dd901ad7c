import dataclasses
import logging

import numpy as np
import pytest

from glassnav import GlassCostmap, GlassnavConfig
from glassnav.config import ModelConfig
from glassnav.errors import InputError, ModelError
from glassnav.model import create_model, save_model
from glassnav.segmenter import (Segmenter, SegmenterConfig, export_onnx, network_size, network_view,
                                resolve_model_path)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    import torch

    torch.manual_seed(0)
    model = create_model("glassformer_b0_fast")
    path = tmp_path_factory.mktemp("m") / "tiny.safetensors"
    card = {**model.default_card, "input_size": [64, 96]}
    save_model(model, path, card)
    return path


def test_network_size_keeps_the_aspect_in_multiples_of_32():
    assert network_size(480, 640, (192, 256)) == (192, 256)
    assert network_size(240, 424, (192, 256)) == (160, 288)  # 16:9 stays about 16:9
    h, w = network_size(480, 848, (192, 256))
    assert h % 32 == 0 and w % 32 == 0 and abs(w / h - 848 / 480) < 0.1
    # a side held at 32 leaves the other the card's pixel count, not its unclamped scale
    assert network_size(4000, 10, (192, 256)) == (1536, 32) and network_size(10, 4000, (192, 256)) == (32, 1536)
    assert network_size(100000, 1, (192, 256)) == (1536, 32)
    assert network_size(20, 24, (32, 32)) == (32, 32)


def test_a_letterbox_card_fits_the_longest_side_and_pads_around_it():
    """The original's training: the longest side to 402, the rest zero padding, centred."""
    card = {"input_size": [402, 402], "resize": "letterbox"}
    assert network_view(480, 640, card).size_hw == (402, 402)
    assert network_view(480, 640, card).box == (50, 0, 302, 402)  # 480 * 402 / 640 = 301.5 -> 302
    assert network_view(640, 480, card).box == (0, 50, 402, 302)
    assert network_view(402, 402, card).box == (0, 0, 402, 402)
    assert network_view(480, 640, {"input_size": [192, 256]}).box == (0, 0, 192, 256)  # keep_aspect


def test_segmenter_letterboxes_for_a_letterbox_card_and_cuts_the_padding_off(tmp_path):
    import torch

    torch.manual_seed(1)
    model = create_model("glassformer_b0").eval()
    assert model.default_card["resize"] == "letterbox"
    path = save_model(model, tmp_path / "lb.safetensors", {**model.default_card, "input_size": [96, 96]})
    seg = Segmenter.from_file(path)
    rng = np.random.default_rng(2)
    rgb = rng.integers(1, 255, (60, 80, 3), dtype=np.uint8)
    prior = np.ones((60, 80), bool)
    rgb_t, mask_t = seg.preprocess(rgb, prior)
    assert rgb_t.shape == (1, 3, 96, 96) and mask_t.shape == (1, 1, 96, 96)
    # 60 x 80 -> 72 x 96 at rows 12..83: zeros above and below in the image and the prior
    assert (rgb_t[..., :12, :] == 0).all() and (rgb_t[..., 84:, :] == 0).all() and (rgb_t[..., 12:84, :] > 0).all()
    assert (mask_t[..., :12, :] == 0).all() and (mask_t[..., 12:84, :] == 1).all()
    with torch.inference_mode():
        logits = model(torch.from_numpy(rgb_t), torch.from_numpy(mask_t))[0, 0].numpy()
    import cv2

    expected = cv2.resize(np.ascontiguousarray(logits[12:84]), (80, 60), interpolation=cv2.INTER_LINEAR)
    assert np.abs(seg.image_logits(rgb, prior) - expected).max() < 1e-5
    assert seg(rgb, prior).shape == (60, 80)


def test_probabilities_at_the_image_size(model_file):
    seg = Segmenter.from_file(model_file)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    prior = np.zeros((120, 160), bool)
    prior[30:90, 40:120] = True
    p = seg.probabilities(rgb, prior)
    assert p.shape == (120, 160) and p.dtype == np.float32 and 0 <= p.min() and p.max() <= 1
    assert np.array_equal(seg(rgb, prior), p >= seg.config.threshold)
    for t in (0.0, 0.2, float(np.median(p)), 0.8, 1.0):  # the mask thresholds logits: same answer
        seg.config.threshold = t
        mask = seg(rgb, prior)
        differ = mask != (p >= t)
        assert np.all(np.abs(p[differ] - t) < 1e-6)  # only float rounding at the threshold itself
    seg.config.threshold = float(np.median(p))
    assert 0.3 < seg(rgb, prior).mean() < 0.7
    rgb_t, mask_t = seg.preprocess(rgb, prior)
    assert rgb_t.shape == (1, 3, 64, 96) and mask_t.shape == (1, 1, 64, 96)
    assert set(np.unique(mask_t)) == {0.0, 1.0}  # nearest-neighbour: still binary
    with pytest.raises(InputError, match="radar_prior"):
        seg.probabilities(rgb, prior[:-1])


def test_card_colour_order_is_applied(model_file):
    seg = Segmenter.from_file(model_file)
    rgb = np.zeros((64, 96, 3), np.uint8)
    rgb[..., 0] = 255  # red
    a = seg.preprocess(rgb, np.zeros((64, 96), bool))[0]
    seg.card = {**seg.card, "rgb_order": "bgr"}
    b = seg.preprocess(rgb, np.zeros((64, 96), bool))[0]
    assert a[0, 0].max() == pytest.approx(1.0) and b[0, 2].max() == pytest.approx(1.0) and b[0, 0].max() == 0


def test_onnx_matches_torch(model_file):
    out, diff = export_onnx(model_file)
    assert diff <= 1e-4
    torch_seg = Segmenter.from_file(model_file)
    onnx_seg = Segmenter.from_file(model_file, SegmenterConfig(backend="onnx"))
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)  # another size than the export's
    prior = rng.random((96, 128)) > 0.5
    assert np.abs(torch_seg.probabilities(rgb, prior) - onnx_seg.probabilities(rgb, prior)).max() < 1e-4


def test_a_graph_exported_from_other_weights_is_refused(model_file, tmp_path):
    import shutil

    import torch

    path = tmp_path / "m.safetensors"
    shutil.copy(model_file, path)
    shutil.copy(model_file.with_suffix(".json"), path.with_suffix(".json"))
    export_onnx(path)
    Segmenter.from_file(path, SegmenterConfig(backend="onnx"))  # the weights it was exported from: fine
    torch.manual_seed(7)  # retrained since: the .onnx beside it is stale
    save_model(create_model("glassformer_b0_fast"), path, {**create_model("glassformer_b0_fast").default_card,
                                                           "input_size": [64, 96]})
    with pytest.raises(ModelError, match="exported from other weights than .*m.safetensors"):
        Segmenter.from_file(path, SegmenterConfig(backend="onnx"))


def test_any_binary_prior_encoding_gives_the_same_mask(model_file):
    seg = Segmenter.from_file(model_file)
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    prior = np.zeros((64, 96), bool)
    prior[10:50, 20:70] = True
    want = seg.probabilities(rgb, prior)
    for encoded in (prior.astype(np.uint8) * 255, prior.astype(np.float32) * 0.9, prior.astype(np.int64)):
        assert np.array_equal(seg.probabilities(rgb, encoded), want)  # a mask file's 0/255, a soft 0.9
    with pytest.raises(InputError, match="rgb: expected a uint8 \\(H, W, 3\\) array, got list"):
        seg(rgb.tolist(), prior)
    with pytest.raises(InputError, match="radar_prior: expected a \\(64, 96\\) array, got list"):
        seg(rgb, prior.tolist())
    with pytest.raises(InputError, match="rgb: expected an image of at least 1 x 1 pixels"):
        seg(rgb[:0], prior[:0])


def test_glass_costmap_loads_the_configured_model(model_file, small_camera):
    config = dataclasses.replace(GlassnavConfig(), camera=small_camera, model=ModelConfig(path=str(model_file)))
    costmap = GlassCostmap(config)
    assert isinstance(costmap.segmenter, Segmenter)
    none = dataclasses.replace(config, model=ModelConfig(path="none"))
    assert GlassCostmap(none).segmenter is None
    with pytest.raises(ModelError, match="no such model"):
        resolve_model_path(str(model_file) + ".missing")


def test_glass_costmap_warns_when_its_prior_is_not_the_one_the_model_was_trained_on(tmp_path, small_camera, caplog):
    model = create_model("glassformer_b0_fast")
    path = tmp_path / "tau.safetensors"
    trained = {"tau_m": 0.8, "surface_step_rel": 0.1}
    save_model(model, path, {**model.default_card, "input_size": [64, 96], "training": {"data": {"prior": trained}}})
    config = dataclasses.replace(GlassnavConfig(), camera=small_camera, model=ModelConfig(path=str(path)))
    for tau_m, step, warned in ((0.8, 0.1, []), (0.1, 0.1, ["tau_m = 0.8"]), (0.8, None, ["surface_step_rel = 0.1"]),
                                (0.1, 0.2, ["tau_m = 0.8", "surface_step_rel = 0.1"])):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="glassnav"):
            GlassCostmap(dataclasses.replace(config, prior=dataclasses.replace(config.prior, tau_m=tau_m,
                                                                               surface_step_rel=step)))
        assert [w for w in ("tau_m = 0.8", "surface_step_rel = 0.1")
                if any(f"prior.{w}," in r.message for r in caplog.records)] == warned


def test_a_failed_export_keeps_the_graph_there_and_leaves_no_temp_file(model_file, tmp_path, monkeypatch):
    import shutil

    from glassnav import segmenter as sg

    path = tmp_path / "m.safetensors"
    shutil.copy(model_file, path)
    shutil.copy(model_file.with_suffix(".json"), path.with_suffix(".json"))
    export_onnx(path)
    before = path.with_suffix(".onnx").read_bytes()
    real = sg._onnx_session

    class Off:  # a graph whose logits are off by 1: fails the 1e-4 check
        def __init__(self, graph, threads):
            self.session = real(graph, threads)

        def get_inputs(self):
            return self.session.get_inputs()

        def run(self, names, feeds):
            return [out + 1.0 for out in self.session.run(names, feeds)]

    monkeypatch.setattr(sg, "_onnx_session", Off)
    with pytest.raises(ModelError, match="differ from PyTorch by 1.00e"):
        export_onnx(path)
    assert path.with_suffix(".onnx").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.onnx", "m.safetensors"]


def test_a_malformed_card_beside_an_original_pt_is_an_error_not_the_default(tmp_path):
    import json

    import torch

    torch.save(create_model("glassformer_b0").state_dict(), tmp_path / "orig.pt")
    assert Segmenter.from_file(tmp_path / "orig.pt").card["input_size"] == [402, 402]  # no card: the default
    good = {"variant": "glassformer_b0", "input_size": [96, 96], "rgb_order": "rgb", "scale": 1 / 255,
            "radar": True, "resize": "letterbox"}
    (tmp_path / "orig.json").write_text(json.dumps(good))
    assert Segmenter.from_file(tmp_path / "orig.pt").card["input_size"] == [96, 96]
    for bad, what in [({"rgb_order": "grb"}, "rgb_order"), ({"input_size": [96]}, "input_size"),
                      ({"resize": "stretch"}, "resize")]:
        (tmp_path / "orig.json").write_text(json.dumps(good | bad))
        with pytest.raises(ModelError, match=f"orig.json: model card: {what}"):
            Segmenter.from_file(tmp_path / "orig.pt")
    (tmp_path / "orig.json").write_text("{not json")
    with pytest.raises(ModelError, match="orig.json: unreadable model card"):
        Segmenter.from_file(tmp_path / "orig.pt")
