"""SegFormerHF: the original code's RGB-only baseline (transformers' SegformerForSemanticSegmentation,
one label) follows transformers' decode head, and its files load in 4.x and 5.x names."""

from __future__ import annotations

import logging

import pytest
import torch
import torch.nn.functional as F

from glassnav.model import GlassFormer, SegFormerHF, create_model, load_model, save_model
from glassnav.model.keys import hf4_to_hf5, is_hf_segmentation
from glassnav.model.train import init_weights
from tests.test_model import inputs, randomize_, read_tsv, reference_file


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def baseline_b0() -> SegFormerHF:
    return randomize_(create_model("segformer_hf_b0"), seed=5).eval()


def _as_hf5(state: dict) -> dict:
    """A 4.x SegformerForSemanticSegmentation state_dict in transformers 5.x names."""
    encoder = {k[len("segformer."):]: v for k, v in state.items() if k.startswith("segformer.")}
    head = {k.replace("decode_head.linear_c.", "decode_head.linear_projections."): v for k, v in state.items()
            if not k.startswith("segformer.")}
    return {**{f"segformer.{k}": v for k, v in hf4_to_hf5(encoder).items()}, **head}


def _decode_head_by_hand(model: SegFormerHF, rgb: torch.Tensor, reverse: bool = True) -> torch.Tensor:
    """transformers' SegformerDecodeHead written out: per-stage linear, resize to stage 0, concatenate
    deepest first, linear_fuse (no bias), BatchNorm (eval), ReLU, classifier; then the resize the
    original evaluation applies."""
    sd = model.state_dict()
    features = model.segformer(rgb)
    size = features[0].shape[-2:]
    maps = []
    for s, f in enumerate(features):
        w, b = sd[f"decode_head.linear_c.{s}.proj.weight"], sd[f"decode_head.linear_c.{s}.proj.bias"]
        y = torch.einsum("bchw,oc->bohw", f, w) + b[:, None, None]
        maps.append(F.interpolate(y, size=size, mode="bilinear", align_corners=False))
    x = F.conv2d(torch.cat(maps[::-1] if reverse else maps, dim=1), sd["decode_head.linear_fuse.weight"])
    x = F.batch_norm(x, sd["decode_head.batch_norm.running_mean"], sd["decode_head.batch_norm.running_var"],
                     sd["decode_head.batch_norm.weight"], sd["decode_head.batch_norm.bias"], False, 0.0, 1e-5)
    logits = F.conv2d(torch.relu(x), sd["decode_head.classifier.weight"], sd["decode_head.classifier.bias"])
    return F.interpolate(logits, size=rgb.shape[-2:], mode="bilinear", align_corners=False)


def test_decode_head_follows_transformers(baseline_b0):
    rgb, mask = inputs(2, 67, 101)
    with torch.inference_mode():
        got = baseline_b0(rgb, mask)
        assert got.shape == (2, 1, 67, 101)
        assert (got - _decode_head_by_hand(baseline_b0, rgb)).abs().max() < 1e-5
        assert (got - _decode_head_by_hand(baseline_b0, rgb, reverse=False)).abs().max() > 1e-3  # order matters
        assert torch.equal(got, baseline_b0(rgb))  # the mask is ignored
    assert baseline_b0.default_card["radar"] is False


def test_b2_keys_are_transformers_segmentation_keys():
    """Encoder keys as SegformerModel 4.x's under 'segformer.', then transformers' decode head (768 wide
    for B2, one label)."""
    rows = read_tsv(reference_file("segformer_b2_state_dict_keys.tsv"))
    with torch.device("meta"):
        state = create_model("segformer_hf_b2").state_dict()
    encoder = [(k[len("segformer."):], tuple(v.shape)) for k, v in state.items() if k.startswith("segformer.")]
    assert encoder == [(r[0], tuple(int(x) for x in r[1].strip("()").split(",") if x.strip())) for r in rows]
    head = {k: tuple(v.shape) for k, v in state.items() if not k.startswith("segformer.")}
    expected = {f"decode_head.linear_c.{s}.proj.{p}": ((768, c) if p == "weight" else (768,))
                for s, c in enumerate((64, 128, 320, 512)) for p in ("weight", "bias")}
    expected |= {"decode_head.linear_fuse.weight": (768, 3072, 1, 1), "decode_head.batch_norm.weight": (768,),
                 "decode_head.batch_norm.bias": (768,), "decode_head.batch_norm.running_mean": (768,),
                 "decode_head.batch_norm.running_var": (768,), "decode_head.batch_norm.num_batches_tracked": (),
                 "decode_head.classifier.weight": (1, 768, 1, 1), "decode_head.classifier.bias": (1,)}
    assert head == expected


@pytest.mark.parametrize("naming", ["4.x", "5.x"])
def test_original_baseline_pt_loads_with_identical_logits(tmp_path, baseline_b0, naming):
    state = baseline_b0.state_dict()
    path = tmp_path / "best_segformer_baseline.pt"
    torch.save(state if naming == "4.x" else _as_hf5(state), path)
    loaded = load_model(path)
    assert isinstance(loaded, SegFormerHF) and loaded.default_card["variant"] == "segformer_hf_b0"
    assert loaded.default_card["rgb_order"] == "rgb" and loaded.default_card["input_size"] == [402, 402]
    rgb, mask = inputs(1, 64, 96)
    with torch.inference_mode():
        assert torch.equal(loaded(rgb, mask), baseline_b0(rgb, mask))


def test_a_narrower_head_and_a_missing_key_are_read_from_the_file(tmp_path):
    model = create_model("segformer_hf_b2", decoder_width=64).eval()
    torch.save(model.state_dict(), tmp_path / "narrow.pt")
    assert load_model(tmp_path / "narrow.pt").decoder_width == 64
    broken = {k: v for k, v in model.state_dict().items() if k != "decode_head.batch_norm.running_var"}
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(Exception, match="1 missing key.*decode_head.batch_norm.running_var"):
        load_model(tmp_path / "broken.pt")


def test_many_labels_or_another_variant_take_only_the_encoder(tmp_path, baseline_b0, caplog):
    """An ADE20k model (150 labels) is encoder weights to start from; asked for a GlassFormer, a baseline
    file gives its encoder too. Either way the dropped head is named in a warning."""
    state = dict(baseline_b0.state_dict())
    ade = {**state, "decode_head.classifier.weight": torch.zeros(150, 256, 1, 1),
           "decode_head.classifier.bias": torch.zeros(150)}
    assert is_hf_segmentation(state) and not is_hf_segmentation(ade)
    torch.save(ade, tmp_path / "ade.pt")
    torch.save(state, tmp_path / "baseline.pt")
    for path, variant in ((tmp_path / "ade.pt", None), (tmp_path / "baseline.pt", "glassformer_b0")):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="glassnav.model.keys"):
            model = load_model(path, variant=variant)
        assert isinstance(model, GlassFormer)
        assert any("ignoring 16 head key(s)" in r.message for r in caplog.records)
        for k, v in model.encoder.state_dict().items():
            assert torch.equal(v, state[f"segformer.{k}"])


def test_training_starts_from_the_original_baseline(tmp_path, baseline_b0):
    torch.save(baseline_b0.state_dict(), tmp_path / "baseline.pt")
    whole = create_model("segformer_hf_b0")
    assert init_weights(whole, tmp_path / "baseline.pt") == []
    assert all(torch.equal(v, baseline_b0.state_dict()[k]) for k, v in whole.state_dict().items())
    glassformer = create_model("glassformer_b0")  # only the encoder fits
    assert init_weights(glassformer, tmp_path / "baseline.pt") == ["fuse", "head", "mlps", "radar_attn.2",
                                                                   "radar_attn.3"]
    ade = {**baseline_b0.state_dict(), "decode_head.classifier.weight": torch.zeros(150, 256, 1, 1),
           "decode_head.classifier.bias": torch.zeros(150)}
    torch.save(ade, tmp_path / "ade.pt")
    reheaded = create_model("segformer_hf_b0")  # as the original re-heads an ADE20k model: all but the classifier
    assert init_weights(reheaded, tmp_path / "ade.pt") == ["decode_head.classifier"]
    assert all(torch.equal(v, ade[k]) for k, v in reheaded.state_dict().items() if "classifier" not in k)
    assert reheaded.decode_head.classifier.weight.shape == (1, 256, 1, 1)
    encoder_only = create_model("segformer_hf_b0")
    torch.save({f"segformer.{k}": v for k, v in baseline_b0.segformer.state_dict().items()}, tmp_path / "enc.pt")
    assert init_weights(encoder_only, tmp_path / "enc.pt") == ["decode_head.batch_norm", "decode_head.classifier",
                                                                "decode_head.linear_c", "decode_head.linear_fuse"]


def test_saved_and_loaded_as_safetensors(tmp_path, baseline_b0):
    path = save_model(baseline_b0, tmp_path / "baseline.safetensors", {"trained_on": "test"})
    loaded = load_model(path)
    assert isinstance(loaded, SegFormerHF) and loaded.architecture == baseline_b0.architecture
    rgb, _ = inputs(1, 64, 64)
    with torch.inference_mode():
        assert torch.equal(loaded(rgb), baseline_b0(rgb))
