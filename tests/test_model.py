"""The segmentation networks: every registered variant builds and runs, B2's parameter names equal the
original GlassFormer checkpoint's, and RadarAttention / the decoder behave as the architecture doc says."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from glassnav.errors import InputError, ModelError
from glassnav.model import (MIT_VARIANTS, GlassFormer, MixTransformer, RadarAttention, SegFormerRGB, create_model,
                            list_models)

_REFERENCE_DIRS = [Path(os.environ.get("GLASSNAV_REFERENCE", "/nonexistent")),
                   Path(__file__).resolve().parents[1] / "shared" / "reference", Path("/work/shared/reference")]


def reference_file(name: str) -> Path:
    for folder in _REFERENCE_DIRS:
        if (folder / name).is_file():
            return folder / name
    pytest.skip(f"reference file {name} not found (set GLASSNAV_REFERENCE)")


def read_tsv(path: Path) -> list[list[str]]:
    """Rows of a tab-separated reference file, comment lines (#) skipped."""
    return [line.rstrip("\n").split("\t") for line in path.read_text().splitlines()
            if line.strip() and not line.startswith("#")]


def inputs(batch: int, height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """rgb in [0, 1] and a binary radar mask at a different size than the image."""
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(batch, 3, height, width, generator=g)
    mask = (torch.rand(batch, 1, height // 2 + 3, width // 2 + 1, generator=g) > 0.5).float()
    return rgb, mask


def randomize_(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Random values in every float parameter and buffer (BatchNorm statistics included)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in module.state_dict().items():
            if not t.is_floating_point():
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            else:
                t.copy_(torch.randn(t.shape, generator=g) * 0.2)
    return module


def assert_gradient_everywhere(model: torch.nn.Module) -> None:
    """Every parameter has a finite gradient, non-zero except attention key biases: adding b to every key
    shifts all scores of a query by the same q.b, which softmax ignores, so their gradient is 0 in exact
    arithmetic."""
    assert [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()] == []
    assert [n for n, p in model.named_parameters()
            if not n.endswith("key.bias") and not p.grad.abs().max() > 0] == []
    key_bias = [p.grad.abs().max() for n, p in model.named_parameters() if n.endswith("key.bias")]
    assert key_bias and max(key_bias) < 1e-5


pytestmark = pytest.mark.usefixtures("one_thread")


SMALL = [n for n in list_models() if "_b0" in n]
LARGE = [n for n in list_models() if "_b0" not in n]


def test_registry_lists_every_factory():
    expected = {f"{p}_b{i}" for p in ("glassformer", "segformer_rgb", "segformer_hf") for i in range(6)}
    expected |= {"glassformer_b0_fast", "segformer_rgb_b0_fast"}
    assert set(list_models()) == expected
    assert list_models("segformer_rgb_*_fast") == ["segformer_rgb_b0_fast"]
    with pytest.raises(ModelError, match="unknown model"):
        create_model("glassformer_b9")


@pytest.mark.parametrize("name", SMALL)
def test_b0_variants_run_and_train(name):
    torch.manual_seed(0)
    # drop-path off: it may cut a whole branch for both samples, leaving its parameters without gradient
    model = create_model(name, drop_path_rate=0.0).train()
    rgb, mask = inputs(2, 64, 96)
    logits = model(rgb, mask)
    assert logits.shape == (2, 1, 64, 96)
    assert torch.isfinite(logits).all()
    (logits * torch.randn_like(logits)).mean().backward()
    assert_gradient_everywhere(model)


@pytest.mark.parametrize("name", [n for n in LARGE if n[-2:] in ("b1", "b2")])
def test_b1_b2_variants_run(name):
    torch.manual_seed(0)
    model = create_model(name).eval()
    with torch.inference_mode():
        logits = model(*inputs(1, 32, 64))
    assert logits.shape == (1, 1, 32, 64)
    assert torch.isfinite(logits).all()


@pytest.mark.parametrize("name", [n for n in LARGE if n[-2:] in ("b3", "b4", "b5")])
def test_deep_variants_build(name):
    """B3..B5 differ from B2 only in block counts: built and shape-checked on the meta device (no memory,
    no compute) to keep the suite fast."""
    with torch.device("meta"):
        model = create_model(name).eval()
        logits = model(*(t.to("meta") for t in inputs(1, 32, 64)))
    assert logits.shape == (1, 1, 32, 64)
    assert [len(b) for b in model.encoder.encoder.block] == list(MIT_VARIANTS[name[-2:]].depths)


def test_drop_path_drops_whole_samples_in_training_only():
    from glassnav.model.mit import DropPath

    torch.manual_seed(0)
    drop, x = DropPath(0.5), torch.randn(64, 5, 3) + 3
    assert torch.equal(drop.eval()(x), x)
    y = drop.train()(x)
    kept = (y != 0).flatten(1).all(1)
    assert torch.equal(kept, (y != 0).flatten(1).any(1))  # per sample: all kept or all dropped
    assert torch.allclose(y[kept], x[kept] * 2) and 10 < int(kept.sum()) < 54


def test_b2_gradient_reaches_every_parameter():
    torch.manual_seed(1)
    model = create_model("glassformer_b2", drop_path_rate=0.0).train()
    logits = model(*inputs(2, 64, 64))
    (logits * torch.randn_like(logits)).mean().backward()
    assert_gradient_everywhere(model)


@pytest.mark.parametrize("variant", list(MIT_VARIANTS))
def test_encoder_parameter_counts_match_the_table(variant):
    with torch.device("meta"):
        encoder = MixTransformer(variant)
    count = sum(p.numel() for p in encoder.parameters())
    assert abs(count / 1e6 - MIT_VARIANTS[variant].params_m) < 0.005


def test_b2_encoder_keys_equal_segformer_model():
    rows = read_tsv(reference_file("segformer_b2_state_dict_keys.tsv"))
    with torch.device("meta"):
        state = MixTransformer("b2").state_dict()
    assert [(k, str(tuple(v.shape))) for k, v in state.items()] == [(r[0], r[1]) for r in rows]


def test_b2_state_dict_equals_original_checkpoint_keys():
    rows = read_tsv(reference_file("glassformer_b2_checkpoint_keys.tsv"))
    assert len(rows) == 422
    state = create_model("glassformer_b2").state_dict()
    assert [(k, str(tuple(v.shape))) for k, v in state.items()] == [(r[0], r[1]) for r in rows]
    assert state["radar_attn.2.gamma"].ndim == 0 and float(state["radar_attn.2.gamma"]) == pytest.approx(0.1)


def test_default_cards():
    for name in list_models():
        with torch.device("meta"):
            model = create_model(name)
        card = model.default_card
        assert card["variant"] == name
        assert card["radar"] is isinstance(model, GlassFormer)
        assert card["scale"] == pytest.approx(1 / 255)
        assert card["mean"] is None and card["std"] is None
        if name.endswith("_fast"):
            assert (card["input_size"], card["rgb_order"], model.decoder_width) == ([192, 256], "rgb", 128)
        else:  # the original weights were trained on RGB at 402 x 402
            width = 768 if name.startswith("segformer_hf_") and name[-2:] not in ("b0", "b1") else 256
            assert (card["input_size"], card["rgb_order"], model.decoder_width) == ([402, 402], "rgb", width)
    # cards are independent copies
    a, b = create_model("glassformer_b0_fast"), create_model("glassformer_b0_fast")
    a.default_card["input_size"][0] = 1
    assert b.default_card["input_size"] == [192, 256]


@pytest.mark.parametrize("size", [(64, 96), (70, 90)])
def test_head_before_resize_gives_the_same_logits(size):
    torch.manual_seed(0)
    model = randomize_(create_model("glassformer_b0_fast")).eval()
    rgb, mask = inputs(2, *size)
    with torch.inference_mode():
        first = model(rgb, mask)
        model.head_before_resize = False
        reference = model(rgb, mask)
    assert first.shape == reference.shape == (2, 1, *size)
    assert (first - reference).abs().max() < 1e-5 * max(1.0, float(reference.abs().max()))


def test_collapsed_decoder_is_the_product_of_its_layers():
    """stage_logit_maps: head . fuse block . mlp per stage, checked on one-hot stage features."""
    torch.manual_seed(0)
    model = randomize_(create_model("segformer_rgb_b0_fast")).eval()
    weights, bias = model.stage_logit_maps()
    width = model.decoder_width
    head, fuse = model.head.weight.reshape(width), model.fuse.weight.reshape(width, 4 * width)
    for s, mlp in enumerate(model.mlps):
        expected = head @ fuse[:, s * width:(s + 1) * width] @ mlp.weight
        assert torch.allclose(weights[s], expected, atol=1e-6)
    zeros = [torch.zeros(1, c, 4, 4) for c in model.encoder.hidden_sizes]
    with torch.no_grad():
        constant = model.decode(zeros, (8, 8))
    assert torch.allclose(constant, bias.expand(1, 1, 8, 8), atol=1e-6)


def test_collapsed_decoder_is_as_close_to_exact_arithmetic_as_the_published_order():
    torch.manual_seed(0)
    model = randomize_(create_model("glassformer_b0_fast")).eval()
    rgb, mask = inputs(1, 96, 128)
    with torch.inference_mode():
        features = [model._radar(s, f, mask) for s, f in enumerate(model.encoder(rgb))]
        collapsed = model.decode(features, (96, 128)).double()
        published = model._decode_as_published(features, (96, 128)).double()
        exact = model.double()._decode_as_published([f.double() for f in features], (96, 128))
    err_collapsed, err_published = (collapsed - exact).abs().max(), (published - exact).abs().max()
    assert err_collapsed <= 2 * err_published + 1e-6


def test_token_convolutions_match_plain_conv2d():
    from glassnav.model.mit import _conv_on_tokens, _tokens_to_map

    torch.manual_seed(0)
    tokens = torch.randn(2, 6 * 10, 16, requires_grad=True)
    for conv in (torch.nn.Conv2d(16, 16, 3, padding=1, groups=16), torch.nn.Conv2d(16, 16, 2, stride=2)):
        grid = _tokens_to_map(tokens, 6, 10)
        got, reference = _conv_on_tokens(conv, grid), conv(grid.contiguous())
        assert got.shape == reference.shape
        assert (got - reference).abs().max() < 1e-5
        got.sum().backward()
        assert conv.weight.grad is not None and conv.weight.grad.abs().sum() > 0


def test_radar_attention_follows_the_equations():
    torch.manual_seed(0)
    attn = randomize_(RadarAttention(16)).eval()
    features, mask = torch.randn(2, 16, 5, 7), (torch.rand(2, 1, 20, 28) > 0.5).float()
    with torch.inference_mode():
        got = attn(features, mask)
        m = F.interpolate(mask, size=(5, 7), mode="bilinear", align_corners=False)
        e = attn.radar_proj(attn.radar_encoder(m)).flatten(2).transpose(1, 2)
        f = features.flatten(2).transpose(1, 2)
        scores = attn.query(e) @ attn.key(f).transpose(1, 2) / 16 ** 0.5
        out = (scores.softmax(-1) @ attn.value(f)).transpose(1, 2).reshape(2, 16, 5, 7)
        assert torch.allclose(got, features + attn.gamma * out, atol=1e-5)


def test_radar_attention_with_a_constant_mask_adds_one_vector():
    """The doc: a constant mask gives identical queries, so the same vector is added everywhere. With the
    radar encoder's zero padding that holds exactly away from the two outer rings of cells."""
    torch.manual_seed(0)
    attn = randomize_(RadarAttention(16)).eval()
    features = torch.randn(2, 16, 9, 11)
    with torch.inference_mode():
        for value in (0.0, 1.0):
            delta = attn(features, torch.full((2, 1, 36, 44), value)) - features
            inner = delta[:, :, 2:-2, 2:-2]
            vector = inner[:, :, :1, :1]
            assert (inner - vector).abs().max() < 1e-5
            assert vector.abs().max() > 1e-3  # not vacuous
            assert (delta[:, :, 0, 0] - vector[:, :, 0, 0]).abs().max() > 1e-4  # the border effect
        varied = attn(features, (torch.rand(2, 1, 36, 44) > 0.5).float()) - features
        assert (varied[:, :, 2:-2, 2:-2] - varied[:, :, 2:3, 2:3]).abs().max() > 1e-3
        attn.gamma.zero_()
        assert torch.equal(attn(features, torch.ones(2, 1, 9, 11)), features)


def test_radar_attention_feeds_only_the_decoder_by_default():
    torch.manual_seed(0)
    model = randomize_(create_model("glassformer_b0_fast")).eval()
    rgb, mask = inputs(1, 64, 96)
    with torch.inference_mode():
        stages = model.encoder(rgb)
        stages[2] = model.radar_attn["2"](stages[2], mask)
        stages[3] = model.radar_attn["3"](stages[3], mask)
        assert torch.equal(model(rgb, mask), model.decode(stages, (64, 96)))
        model.radar_feeds_encoder = True
        hooked = model.encoder(rgb, stage_hook=lambda s, f: model.radar_attn[str(s)](f, mask) if s in (2, 3) else f)
        into_encoder = model(rgb, mask)
        assert torch.equal(into_encoder, model.decode(hooked, (64, 96)))
        assert (into_encoder - model.decode(stages, (64, 96))).abs().max() > 1e-4


def test_segformer_rgb_ignores_the_mask():
    model = create_model("segformer_rgb_b0_fast").eval()
    rgb, mask = inputs(1, 64, 64)
    with torch.inference_mode():
        assert torch.equal(model(rgb), model(rgb, mask))
        assert torch.equal(model(rgb, mask), model(rgb, 1 - mask))
    assert isinstance(model, SegFormerRGB) and not hasattr(model, "radar_attn")


def test_glassformer_uses_the_mask():
    model = randomize_(create_model("glassformer_b0_fast")).eval()
    rgb, mask = inputs(1, 64, 64)
    assert (model.predict(rgb, mask) - model.predict(rgb, 1 - mask)).abs().max() > 1e-4


def test_inputs_are_checked():
    model = create_model("glassformer_b0_fast").eval()
    rgb, mask = inputs(2, 64, 64)
    with pytest.raises(InputError, match="rgb"):
        model(rgb[:, :1], mask)
    with pytest.raises(InputError, match="float"):
        model((rgb * 255).to(torch.uint8), mask)
    with pytest.raises(InputError, match="radar_mask"):
        model(rgb, torch.cat([mask, mask[:1]]))
    with pytest.raises(InputError, match="radar_mask"):
        model(rgb, mask[:, 0])
    with torch.inference_mode():  # one mask for the whole batch broadcasts, as in the original
        assert torch.equal(model(rgb, mask[:1]), model(rgb, mask[:1].expand(2, -1, -1, -1)))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the classic exporter, as glassnav.segmenter uses
def test_onnx_export_matches_pytorch(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    model = randomize_(create_model("glassformer_b0_fast")).eval()
    rgb, mask = inputs(1, 64, 96)
    path = tmp_path / "m.onnx"
    torch.onnx.export(model, (rgb, mask), str(path), input_names=["rgb", "radar_mask"], output_names=["logits"],
                      dynamic_axes={"rgb": {2: "h", 3: "w"}, "radar_mask": {2: "h", 3: "w"}}, opset_version=17,
                      dynamo=False)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rgb, mask = inputs(1, 96, 64, seed=1)  # another size than the exported one
    got = session.run(None, {"rgb": rgb.numpy(), "radar_mask": mask.numpy()})[0]
    with torch.inference_mode():
        expected = model(rgb, mask).numpy()
    assert got.shape == (1, 1, 96, 64)
    assert abs(got - expected).max() < 1e-4


def test_inputs_too_small_for_stage_0_are_refused_by_name():
    model = create_model("glassformer_b0").eval()
    with pytest.raises(InputError, match=r"rgb: expected H and W of at least 29 pixels, got \(28, 64\)"):
        model(torch.zeros(1, 3, 28, 64), torch.zeros(1, 1, 28, 64))
    with torch.no_grad():
        assert model(torch.zeros(1, 3, 29, 29), torch.zeros(1, 1, 29, 29)).shape == (1, 1, 29, 29)
