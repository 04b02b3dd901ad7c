"""Weights files: the key remaps round-trip over every key of the reference tables, every supported file
loads into a model with the same logits / encoder weights, and bad files raise ModelError."""

from __future__ import annotations

import json

import pytest
import torch

import glassnav
from glassnav.errors import ModelError
from glassnav.model import GlassFormer, SegFormerRGB, create_model, list_models, load_card, load_model, save_model
from glassnav.model.checkpoint import infer_architecture
from glassnav.model.keys import (detect_scheme, hf4_to_hf5, hf4_to_nvlabs, hf5_key_to_hf4, hf5_to_hf4, model_state_dict,
                                 nvlabs_to_hf4)
from tests.test_model import inputs, randomize_, read_tsv, reference_file


pytestmark = pytest.mark.usefixtures("one_thread")


def _shape(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.strip("()").split(",") if v.strip())


@pytest.fixture(scope="module")
def segformer_rows() -> list[list[str]]:
    return read_tsv(reference_file("segformer_b2_state_dict_keys.tsv"))


@pytest.fixture(scope="module")
def b2_hf4(segformer_rows) -> dict[str, torch.Tensor]:
    """Random tensors under every 4.x key of the reference MiT-B2 table, at its shapes."""
    g = torch.Generator().manual_seed(0)
    return {row[0]: torch.randn(_shape(row[1]), generator=g) for row in segformer_rows}


@pytest.fixture(scope="module")
def reference_b0() -> GlassFormer:
    return randomize_(create_model("glassformer_b0"), seed=3).eval()


def _logits(model, size=(64, 96)):
    with torch.inference_mode():
        return model(*inputs(2, *size))


# --- remaps ----------------------------------------------------------------------------------------------

def test_hf5_remap_matches_the_table_and_round_trips(segformer_rows, b2_hf4):
    assert len(segformer_rows) == 364
    for hf4, _, hf5 in segformer_rows:
        assert hf5_key_to_hf4(hf5) == hf4
    b2_hf5 = {row[2]: b2_hf4[row[0]] for row in segformer_rows}
    assert list(hf4_to_hf5(b2_hf4)) == [row[2] for row in segformer_rows]
    mapped = hf5_to_hf4(b2_hf5)
    assert list(mapped) == [row[0] for row in segformer_rows]
    assert all(mapped[k] is b2_hf4[k] for k in mapped)
    assert list(hf4_to_hf5(mapped)) == list(b2_hf5)
    with pytest.raises(ModelError, match="not transformers 5.x"):
        hf5_to_hf4({**b2_hf5, "stages.0.blocks.0.attention.bogus.weight": torch.zeros(1)})


def test_nvlabs_remap_round_trips(b2_hf4):
    nv = hf4_to_nvlabs(b2_hf4)
    blocks = 3 + 4 + 6 + 3
    assert len(nv) == len(b2_hf4) - 2 * blocks  # key + value weight and bias fuse into attn.kv
    for key in ("patch_embed1.proj.weight", "patch_embed1.norm.bias", "block1.0.norm1.weight",
                "block1.0.attn.q.weight", "block1.0.attn.sr.weight", "block1.0.attn.norm.weight",
                "block1.0.attn.proj.bias", "block1.0.norm2.weight", "block1.0.mlp.fc1.weight",
                "block1.0.mlp.dwconv.dwconv.weight", "block1.0.mlp.fc2.bias", "block4.2.attn.kv.bias", "norm4.weight"):
        assert key in nv
    assert not any(".key." in k or ".value." in k or k.startswith("encoder.") for k in nv)
    kv = nv["block3.5.attn.kv.weight"]
    assert kv.shape == (640, 320)
    assert torch.equal(kv[:320], b2_hf4["encoder.block.2.5.attention.self.key.weight"])
    assert torch.equal(kv[320:], b2_hf4["encoder.block.2.5.attention.self.value.weight"])
    back = nvlabs_to_hf4(nv)
    assert set(back) == set(b2_hf4)
    assert all(torch.equal(back[k], b2_hf4[k]) for k in b2_hf4)
    assert hf4_to_nvlabs(back).keys() == nv.keys()


def test_nvlabs_remap_refuses_what_it_cannot_name(b2_hf4):
    nv = hf4_to_nvlabs(b2_hf4)
    stray = {**nv, "block1.0.attn.bogus.weight": torch.zeros(1)}
    with pytest.raises(ModelError, match="1 key.*not NVlabs MiT keys.*block1.0.attn.bogus.weight"):
        nvlabs_to_hf4(stray)
    loose = nvlabs_to_hf4(stray, strict=False)  # kept as is, so the loader lists it as unexpected
    assert "block1.0.attn.bogus.weight" in loose and len(loose) == len(b2_hf4) + 1
    lone_key = {k: v for k, v in b2_hf4.items() if k != "encoder.block.0.0.attention.self.value.weight"}
    with pytest.raises(ModelError, match="pairs to fuse into attn.kv.*block1.0.attn.kv.weight"):
        hf4_to_nvlabs(lone_key)
    with pytest.raises(ModelError, match="1 key.*not encoder keys.*decode_head.x"):
        hf4_to_nvlabs({**b2_hf4, "decode_head.x": torch.zeros(1)})
    assert "decode_head.x" in hf4_to_nvlabs({**b2_hf4, "decode_head.x": torch.zeros(1)}, strict=False)


def test_scheme_detection(b2_hf4):
    hf5 = hf4_to_hf5(b2_hf4)
    nv = hf4_to_nvlabs(b2_hf4)
    assert detect_scheme(b2_hf4) == ("hf4", "encoder.")
    assert detect_scheme({k.removeprefix("encoder."): v for k, v in b2_hf4.items()}) == ("hf4", "")
    assert detect_scheme({f"segformer.{k}": v for k, v in b2_hf4.items()}) == ("hf4", "segformer.encoder.")
    assert detect_scheme(hf5) == ("hf5", "")
    assert detect_scheme({f"encoder.{k}": v for k, v in hf5.items()}) == ("hf5", "encoder.")
    assert detect_scheme(nv) == ("nvlabs", "")
    assert detect_scheme({f"backbone.{k}": v for k, v in nv.items()}) == ("nvlabs", "backbone.")
    with torch.device("meta"):
        assert detect_scheme(create_model("glassformer_b0").state_dict()) == ("glassformer", "")
    with pytest.raises(ModelError, match="unrecognised"):
        detect_scheme({"conv1.weight": torch.zeros(1)})


def test_architecture_is_inferred_for_every_variant():
    from glassnav.model.checkpoint import _registered_for

    for name in list_models():
        with torch.device("meta"):
            model = create_model(name)
        arch = infer_architecture(model.state_dict())
        assert arch.items() <= model.architecture.items()
        assert _registered_for(arch) == name


# --- whole-model files -----------------------------------------------------------------------------------

@pytest.mark.parametrize("wrap", [None, "state_dict", "model"])
def test_original_pt_loads_with_identical_logits(tmp_path, reference_b0, wrap):
    state = reference_b0.state_dict()
    path = tmp_path / "glassformer.pt"
    torch.save(state if wrap is None else {wrap: state, "epoch": 7}, path)
    loaded = load_model(path)
    assert isinstance(loaded, GlassFormer) and not loaded.training
    assert loaded.default_card["variant"] == "glassformer_b0"
    assert loaded.default_card["rgb_order"] == "rgb" and loaded.default_card["input_size"] == [402, 402]
    assert loaded.default_card["resize"] == "letterbox"  # as the original trained
    assert torch.equal(_logits(loaded), _logits(reference_b0))


def test_pt_with_a_transformers_5_encoder_loads(tmp_path, reference_b0):
    state = reference_b0.state_dict()
    encoder = {k.removeprefix("encoder."): v for k, v in state.items() if k.startswith("encoder.")}
    renamed = {f"encoder.{k}": v for k, v in hf4_to_hf5(encoder).items()}
    renamed.update({k: v for k, v in state.items() if not k.startswith("encoder.")})
    assert model_state_dict(renamed).keys() == state.keys()
    torch.save(renamed, tmp_path / "gf5.pt")
    assert torch.equal(_logits(load_model(tmp_path / "gf5.pt")), _logits(reference_b0))


def test_fast_and_rgb_only_files_come_back_as_their_variant(tmp_path):
    for name, cls in (("glassformer_b0_fast", GlassFormer), ("segformer_rgb_b0_fast", SegFormerRGB)):
        model = randomize_(create_model(name), seed=4).eval()
        torch.save(model.state_dict(), tmp_path / f"{name}.pth")
        loaded = load_model(tmp_path / f"{name}.pth")
        assert type(loaded) is cls and loaded.default_card["variant"] == name
        assert torch.equal(_logits(loaded), _logits(model))


# --- encoder-only files ----------------------------------------------------------------------------------

def _assert_encoder_equals(model, source: dict[str, torch.Tensor]):
    encoder = model.encoder.state_dict()
    assert encoder.keys() == source.keys()
    assert all(torch.equal(encoder[k], source[k]) for k in source)


@pytest.mark.parametrize("layout", ["hf4", "hf4 segformer.encoder. + classifier", "hf5", "hf5 encoder.",
                                    "nvlabs + head", "nvlabs wrapped"])
def test_encoder_only_files_fill_the_encoder(tmp_path, layout):
    source = randomize_(create_model("glassformer_b0"), seed=5).encoder.state_dict()
    if layout == "hf4":
        state = source
    elif layout.startswith("hf4 segformer"):
        state = {f"segformer.{k}": v for k, v in source.items()}
        state.update({"classifier.weight": torch.randn(1000, 256), "classifier.bias": torch.randn(1000)})
    elif layout == "hf5":
        state = hf4_to_hf5(source)
    elif layout == "hf5 encoder.":
        state = {f"encoder.{k}": v for k, v in hf4_to_hf5(source).items()}
    else:
        state = hf4_to_nvlabs(source)
        state.update({"head.weight": torch.randn(1000, 256), "head.bias": torch.randn(1000)})
        if layout == "nvlabs wrapped":
            state = {"state_dict": state}
    path = tmp_path / "encoder.pth"
    torch.save(state, path)
    model = load_model(path)
    assert isinstance(model, GlassFormer) and model.default_card["variant"] == "glassformer_b0"
    assert model.decoder_width == 256
    _assert_encoder_equals(model, source)
    fast = load_model(path, variant="glassformer_b0_fast")
    assert fast.decoder_width == 128
    _assert_encoder_equals(fast, source)
    assert torch.isfinite(_logits(fast)).all()


def test_encoder_only_variant_must_agree(tmp_path):
    with torch.device("meta"):
        shapes = create_model("glassformer_b1").encoder.state_dict()
    torch.save({k: torch.zeros(v.shape) for k, v in shapes.items()}, tmp_path / "b1.pth")
    with pytest.raises(ModelError, match="MiT-B1"):
        load_model(tmp_path / "b1.pth", variant="b2")
    with pytest.raises(ModelError, match="shape mismatch"):
        load_model(tmp_path / "b1.pth", variant="glassformer_b0")


# --- our own files ---------------------------------------------------------------------------------------

def test_safetensors_round_trip_fp32_and_fp16(tmp_path):
    model = randomize_(create_model("glassformer_b0_fast"), seed=6).eval()
    path = save_model(model, tmp_path / "models" / "gf.safetensors", {"trained_on": "unit test", "epochs": 1})
    assert path.is_file() and path.with_suffix(".json").is_file()
    assert sorted(p.name for p in path.parent.iterdir()) == ["gf.json", "gf.safetensors"]  # no temp files
    card = load_card(path)
    assert card == json.loads(path.with_suffix(".json").read_text())
    assert card["variant"] == "glassformer_b0_fast" and card["trained_on"] == "unit test"
    assert card["architecture"] == model.architecture and card["dtype"] == "float32"
    loaded = load_model(path)
    assert loaded.default_card == card
    assert torch.equal(_logits(loaded), _logits(model))

    half = save_model(model, tmp_path / "gf16.safetensors", {}, dtype=torch.float16)
    assert half.stat().st_size < 0.6 * path.stat().st_size
    assert load_card(half)["dtype"] == "float16"
    assert (_logits(load_model(half)) - _logits(model)).abs().max() < 1e-2

    assert type(load_model(half, variant="b0")) is GlassFormer
    with pytest.raises(ModelError, match="MiT-B0"):
        load_model(half, variant="mit_b2")
    with pytest.raises(ModelError, match="unknown variant"):
        load_model(half, variant="b7")

    half.with_suffix(".json").unlink()  # the card embedded in the file stands in for a lost JSON
    assert load_card(half)["variant"] == "glassformer_b0_fast"
    assert type(load_model(half)) is GlassFormer


def test_save_model_checks_its_arguments(tmp_path):
    model = create_model("segformer_rgb_b0_fast")
    with pytest.raises(ModelError, match=".safetensors"):
        save_model(model, tmp_path / "m.pt", {})
    with pytest.raises(ModelError, match="rgb_order"):
        save_model(model, tmp_path / "m.safetensors", {"rgb_order": "rbg"})
    with pytest.raises(ModelError, match="resize must be one of 'keep_aspect', 'letterbox', got 'stretch'"):
        save_model(model, tmp_path / "m.safetensors", {"resize": "stretch"})
    with pytest.raises(ModelError, match="dtype"):
        save_model(model, tmp_path / "m.safetensors", {}, dtype="int8")
    assert list(tmp_path.iterdir()) == []


def test_load_card_errors(tmp_path):
    with pytest.raises(ModelError, match="no model card"):
        load_card(tmp_path / "missing.safetensors")
    (tmp_path / "bad.json").write_text(json.dumps({"variant": "x", "input_size": [192], "rgb_order": "rgb",
                                                   "scale": 1, "radar": True}))
    with pytest.raises(ModelError, match="input_size"):
        load_card(tmp_path / "bad.safetensors")


# --- bad files -------------------------------------------------------------------------------------------

def test_mismatched_file_names_missing_and_unexpected_keys(tmp_path, reference_b0):
    state = dict(reference_b0.state_dict())
    del state["fuse.weight"], state["radar_attn.3.query.bias"]
    state["decoder.extra.weight"] = torch.zeros(3)
    state["mlps.1.weight"] = torch.zeros(256, 7)
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ModelError) as info:
        load_model(tmp_path / "bad.pt")
    message = str(info.value)
    for text in ("2 missing", "fuse.weight", "radar_attn.3.query.bias", "1 unexpected", "decoder.extra.weight",
                 "shape mismatch", "mlps.1.weight (file (256, 7) vs model (256, 64))"):
        assert text in message
    assert set(info.value.missing) == {"fuse.weight", "radar_attn.3.query.bias"}
    assert info.value.unexpected == ["decoder.extra.weight"]

    save_model(create_model("glassformer_b0_fast"), tmp_path / "fast.safetensors", {})
    with pytest.raises(ModelError, match="shape mismatch"):
        load_model(tmp_path / "fast.safetensors", variant="glassformer_b0")


@pytest.mark.parametrize("name", ["corrupt.pt", "corrupt.safetensors"])
def test_corrupt_files_raise_model_error(tmp_path, name):
    (tmp_path / name).write_bytes(b"\x80\x02not really weights" * 20)
    with pytest.raises(ModelError):
        load_model(tmp_path / name)
    with pytest.raises(ModelError, match="no such"):
        load_model(tmp_path / "absent.pt")


_UNPICKLED = []


def _payload():
    _UNPICKLED.append("ran")
    return "payload"


class Payload:
    """An object whose unpickling would call code: weights_only loading must refuse it."""

    def __reduce__(self):
        return _payload, ()


def test_pickled_objects_are_refused(tmp_path, reference_b0):
    torch.save({"state_dict": reference_b0.state_dict(), "extra": Payload()}, tmp_path / "evil.pt")
    with pytest.raises(ModelError, match="refused"):
        load_model(tmp_path / "evil.pt")
    assert _UNPICKLED == []


def test_package_exports_load_model():
    assert glassnav.load_model is load_model
    assert "load_model" in glassnav.__all__


def test_weights_that_hold_nan_or_integers_are_refused(tmp_path, reference_b0):
    state = {k: v.clone() for k, v in reference_b0.state_dict().items()}
    state["head.weight"][0, 0] = float("nan")
    state["fuse.bias"] = torch.full_like(state["fuse.bias"], float("inf"))
    torch.save(state, tmp_path / "nan.pt")
    with pytest.raises(ModelError, match=r"2 tensor\(s\) holding NaN or infinity: .*head.weight") as info:
        load_model(tmp_path / "nan.pt")
    assert "fuse.bias" in str(info.value)
    state = {k: v.clone() for k, v in reference_b0.state_dict().items()}
    state["head.weight"] = state["head.weight"].round().to(torch.int64)
    torch.save(state, tmp_path / "int.pt")
    with pytest.raises(ModelError, match=r"not float where the model's are: head.weight"):
        load_model(tmp_path / "int.pt")


def test_a_weight_under_two_namings_is_refused(tmp_path, reference_b0):
    state = reference_b0.state_dict()
    encoder = {k.removeprefix("encoder."): v for k, v in state.items() if k.startswith("encoder.")}
    both = dict(state) | {f"encoder.{k}": torch.zeros_like(v) for k, v in hf4_to_hf5(encoder).items()}
    torch.save(both, tmp_path / "both.pt")
    with pytest.raises(ModelError, match=r"appear twice under different key names .*encoder\.patch_embeddings"):
        load_model(tmp_path / "both.pt")


def test_card_numbers_must_be_finite_and_not_booleans(tmp_path):
    model = create_model("segformer_rgb_b0_fast")
    for card, what in [({"mean": [float("nan"), 0.0, 0.0], "std": [1.0, 1.0, 1.0]}, "mean must be three finite"),
                       ({"mean": [0.0, 0.0, 0.0], "std": [float("inf"), 1.0, 1.0]}, "std must be three finite"),
                       ({"mean": [0.0, 0.0, 0.0], "std": [1e-300, 1.0, 1.0]}, "std must be 1e-6 or more"),
                       ({"input_size": [True, 96]}, "input_size"), ({"scale": True}, "scale")]:
        with pytest.raises(ModelError, match=what):
            save_model(model, tmp_path / "m.safetensors", card)
    assert list(tmp_path.iterdir()) == []
    save_model(model, tmp_path / "m.safetensors", {})
    card = json.loads((tmp_path / "m.json").read_text())
    (tmp_path / "m.json").write_text(json.dumps(card | {"architecture": card["architecture"] | {"encoder": "b9"}}))
    with pytest.raises(ModelError, match=r"m\.json: model card architecture cannot be built: .*b9"):
        load_model(tmp_path / "m.safetensors")
    (tmp_path / "m.json").write_text(json.dumps(card | {"architecture": {"class": ["GlassFormer"]}}))
    with pytest.raises(ModelError, match="architecture must be an object naming its class"):
        load_model(tmp_path / "m.safetensors")
    (tmp_path / "m.json").write_text(json.dumps(card).replace('"std": null', '"std": NaN').replace('"mean": null', '"mean": [0, 0, 0]'))
    with pytest.raises(ModelError, match="std must be three finite"):
        load_card(tmp_path / "m.safetensors")
