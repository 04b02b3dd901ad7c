"""Weights files: foreign key names mapped to ours, loading every supported file, saving our own.

Our names ("hf4") are transformers 4.x ``SegformerModel``'s for the encoder (``encoder.patch_embeddings.
{s}``, ``encoder.block.{s}.{j}``, ``encoder.layer_norm.{s}``) and the original GlassFormer's around it, so
a GlassFormer ``.pt`` needs no renaming. Two other encoder schemes are mapped:

- transformers 5.x: ``stages.{s}.patch_embeddings``, ``stages.{s}.blocks.{j}.*``,
  ``stages.{s}.layer_norm``;
- NVlabs ``mit_b*.pth``: ``patch_embed{s+1}.proj|norm``, ``block{s+1}.{j}.*`` with key and
  value fused in ``attn.kv`` (2C, C), first half K, ``norm{s+1}``. NVlabs used LayerNorm eps 1e-6 in the
  blocks; we keep HuggingFace's 1e-5 everywhere (as transformers does for the same converted weights).

Files are read with ``torch.load(weights_only=True)`` only: a pickle holding anything but tensors and
plain containers is refused with ModelError. Our own format is ``.safetensors`` plus a ``.json`` card of
the same stem (also embedded in the safetensors metadata, used when the JSON is missing).
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from glassnav.inputs import is_finite_number
from glassnav.errors import ModelError
from glassnav.model.glassformer import build_from_architecture, create_model, list_models
from glassnav.model.keys import (detect_scheme, encoder_state_dict, hf_segmentation_state_dict, is_hf_segmentation,
                                 listing, model_state_dict)
from glassnav.model.mit import MIT_VARIANTS, mit_config
from glassnav.segmenter import RESIZE_MODES

log = logging.getLogger(__name__)

CARD_FORMAT = "glassnav-model"
CARD_VERSION = 1
_CARD_METADATA_KEY = "glassnav_card"

# --- architecture inference ------------------------------------------------------------------------------

def infer_mit_variant(mit_state_dict: Mapping[str, torch.Tensor], prefix: str = "encoder.") -> str:
    """"b0".."b5" from hidden sizes (patch-embedding widths) and block counts of MiT weights in our
    names (``prefix`` in front of ``patch_embeddings``)."""
    hidden, depths = [], []
    for s in range(4):
        key = f"{prefix}patch_embeddings.{s}.proj.weight"
        if key not in mit_state_dict:
            raise ModelError(f"cannot tell the MiT variant: no '{key}' in the weights")
        hidden.append(int(mit_state_dict[key].shape[0]))
        rx = re.compile(rf"^{re.escape(prefix)}block\.{s}\.(\d+)\.")
        blocks = {int(m[1]) for k in mit_state_dict if (m := rx.match(k))}
        depths.append(max(blocks) + 1 if blocks else 0)
    for name, cfg in MIT_VARIANTS.items():
        if list(cfg.hidden_sizes) == hidden and list(cfg.depths) == depths:
            return name
    raise ModelError(f"weights with hidden sizes {hidden} and depths {depths} match no MiT variant "
                     f"({', '.join(f'{n}: {list(c.hidden_sizes)} {list(c.depths)}' for n, c in MIT_VARIANTS.items())})")


def infer_architecture(state_dict: Mapping[str, torch.Tensor]) -> dict:
    """The ``architecture`` dict of a whole model's state_dict (our names): class, encoder, decoder width,
    radar stages. SegFormerHF's names (``segformer.encoder.*``, ``decode_head.*``) give a SegFormerHF."""
    if (first := state_dict.get("decode_head.linear_c.0.proj.weight")) is not None:
        return {"class": "SegFormerHF", "encoder": infer_mit_variant(state_dict, prefix="segformer.encoder."),
                "decoder_width": int(first.shape[0])}
    encoder = infer_mit_variant(state_dict, prefix="encoder.encoder.")
    width_key = "mlps.0.weight" if "mlps.0.weight" in state_dict else "fuse.weight"
    if width_key not in state_dict:
        raise ModelError("cannot tell the decoder width: no 'mlps.0.weight' or 'fuse.weight' in the weights")
    arch = {"encoder": encoder, "decoder_width": int(state_dict[width_key].shape[0])}
    stages = sorted({int(m[1]) for k in state_dict if (m := re.match(r"^radar_attn\.(\d+)\.", k))})
    if stages:
        return {"class": "GlassFormer", **arch, "radar_stages": stages}
    return {"class": "SegFormerRGB", **arch}


#: The registered variants of each model class are named ``{prefix}_{encoder}`` (and ``..._fast``).
_VARIANT_PREFIX = {"GlassFormer": "glassformer", "SegFormerRGB": "segformer_rgb", "SegFormerHF": "segformer_hf"}


def _registered_for(arch: dict) -> str | None:
    """The registered variant whose defaults have this architecture (checked on the meta device)."""
    prefix = _VARIANT_PREFIX[arch["class"]]
    for name in (f"{prefix}_{arch['encoder']}", f"{prefix}_{arch['encoder']}_fast"):
        if name in list_models():
            with torch.device("meta"):
                candidate = create_model(name).architecture
            if all(candidate.get(k) == v for k, v in arch.items()):
                return name
    return None


def _check_encoder_variant(variant: str, encoder: str, source) -> None:
    """A MiT name given as ``variant`` must name the encoder the weights hold."""
    try:
        wanted = mit_config(variant).name
    except ValueError:
        raise ModelError(f"unknown variant {variant!r}: give a registered model ({', '.join(list_models())}) "
                         f"or a MiT variant b0..b5") from None
    if wanted != encoder:
        raise ModelError(f"{source}: the weights hold a MiT-{encoder.upper()} encoder, not the requested {variant!r}")


def _model_for(arch: dict, variant: str | None, source) -> nn.Module:
    """Build the model for inferred ``arch``; ``variant`` (a registered name, or a MiT name that must
    agree with the weights) overrides the choice."""
    if variant is not None and variant in list_models():
        return create_model(variant)
    if variant is not None:
        _check_encoder_variant(variant, arch["encoder"], source)
    name = _registered_for(arch)
    if name is not None:
        return create_model(name)
    extra = {k: v for k, v in arch.items() if k not in ("class", "encoder")}
    return create_model(f"{_VARIANT_PREFIX[arch['class']]}_{arch['encoder']}", **extra)


# --- loading ---------------------------------------------------------------------------------------------

def load_state_dict_strict(module: nn.Module, state_dict: Mapping[str, torch.Tensor], source="weights",
                           key_prefix: str = "") -> None:
    """``module.load_state_dict(strict=True)`` that first lists every missing and unexpected key and
    every shape mismatch in one ModelError (attributes ``missing``, ``unexpected``, ``mismatched``)."""
    expected = module.state_dict()
    tensors = {k: v for k, v in state_dict.items() if isinstance(v, torch.Tensor)}
    # not tensors, or integers / bools where the model holds floats (silently cast otherwise)
    bad_values = [key_prefix + k for k, v in state_dict.items() if k not in tensors
                  or (k in expected and expected[k].is_floating_point() and not v.is_floating_point())]
    missing = [key_prefix + k for k in expected if k not in state_dict]
    unexpected = [key_prefix + k for k in state_dict if k not in expected]
    mismatched = [(key_prefix + k, tuple(tensors[k].shape), tuple(expected[k].shape))
                  for k in expected if k in tensors and tuple(tensors[k].shape) != tuple(expected[k].shape)]
    # a NaN weight makes every logit NaN, and a NaN logit is never glass: a detector that finds nothing
    not_finite = [key_prefix + k for k, v in tensors.items()
                  if k in expected and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if missing or unexpected or mismatched or bad_values or not_finite:
        name = getattr(module, "default_card", {}).get("variant") or type(module).__name__
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s): {listing(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s): {listing(unexpected)}")
        if mismatched:
            shown = [f"{k} (file {a} vs model {b})" for k, a, b in mismatched]
            parts.append(f"{len(mismatched)} shape mismatch(es): {listing(shown)}")
        if bad_values:
            parts.append(f"{len(bad_values)} value(s) that are not tensors, or not float where the model's are: "
                         f"{listing(bad_values)}")
        if not_finite:
            parts.append(f"{len(not_finite)} tensor(s) holding NaN or infinity: {listing(not_finite)}")
        error = ModelError(f"{source}: weights do not fit {name}: " + "; ".join(parts))
        error.missing, error.unexpected, error.mismatched = missing, unexpected, mismatched
        raise error
    module.load_state_dict(state_dict, strict=True)


def model_from_state_dict(state_dict: Mapping[str, torch.Tensor], variant: str | None = None,
                          source="state_dict") -> nn.Module:
    """A model (eval mode) from a state_dict of any supported scheme: a whole GlassFormer / SegFormerRGB,
    the original code's RGB-only baseline (a one-label transformers ``SegformerForSemanticSegmentation``,
    giving a SegFormerHF), or encoder-only weights giving a GlassFormer with a fresh decoder (``variant``
    picks another registered model, e.g. "glassformer_b0_fast" or "segformer_rgb_b2"; a variant other
    than a ``segformer_hf_*`` takes only the encoder of a SegformerForSemanticSegmentation)."""
    if is_hf_segmentation(state_dict) and (variant is None or variant.startswith("segformer_hf_")
                                           or variant not in list_models()):
        state = hf_segmentation_state_dict(state_dict)
        model = _model_for(infer_architecture(state), variant, source)
        load_state_dict_strict(model, state, f"{source} (transformers SegformerForSemanticSegmentation)")
        return model.eval()
    scheme, _ = detect_scheme(state_dict)
    if scheme == "glassformer":
        state = model_state_dict(state_dict)
        if variant is not None and variant in list_models():
            model = create_model(variant)  # no inference needed: the strict load names what differs
        else:
            model = _model_for(infer_architecture(state), variant, source)
        load_state_dict_strict(model, state, source)
    else:
        mit, scheme, _ = encoder_state_dict(state_dict)
        arch = {"class": "GlassFormer", "encoder": infer_mit_variant(mit)}
        if variant is None:
            model = create_model(f"glassformer_{arch['encoder']}")
        else:
            model = _model_for(arch, variant, source)
        load_state_dict_strict(model.encoder, mit, f"{source} ({scheme} encoder)", key_prefix="encoder.")
    return model.eval()


def load_model(path: str | os.PathLike, variant: str | None = None) -> nn.Module:
    """A model in eval mode from a weights file.

    Accepts our ``.safetensors`` with its ``.json`` card (the card rebuilds the model and becomes
    ``model.default_card``); an original GlassFormer ``.pt`` / ``.pth`` (a state_dict, possibly wrapped
    as ``{'state_dict': ...}`` or ``{'model': ...}``, encoder in transformers 4.x or 5.x names); the
    original code's RGB-only baseline (transformers ``SegformerForSemanticSegmentation`` with one label,
    4.x or 5.x names), giving a SegFormerHF; and encoder-only files (transformers ``SegformerModel``
    4.x / 5.x, with or without an ``encoder.`` / ``segformer.encoder.`` prefix, or NVlabs
    ``mit_b*.pth``), which give a GlassFormer with a fresh decoder. The variant is inferred from shapes unless ``variant`` (a registered name or b0..b5) is
    given. Any mismatch raises ModelError naming the missing and unexpected keys.
    """
    path = Path(path)
    state = read_state_dict(path)
    if path.suffix == ".safetensors":
        card = _find_card(path)
        if card is not None and "architecture" in card:
            if variant is not None and variant in list_models():
                model = create_model(variant)
            else:
                try:
                    model = build_from_architecture(card["architecture"])
                except (ModelError, TypeError, ValueError, KeyError) as exc:
                    raise ModelError(f"{card_path(path)}: model card architecture cannot be built: {exc}") from None
                if variant is not None:
                    _check_encoder_variant(variant, model.encoder.config.name, path)
            load_state_dict_strict(model, state, path)
            model.default_card = card
            return model.eval()
    return model_from_state_dict(state, variant, source=path)


def read_state_dict(path: str | os.PathLike) -> dict:
    """The raw tensors of any weights file :func:`load_model` reads, in the file's own naming."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such model file")
    return _read_safetensors(path) if path.suffix == ".safetensors" else _unwrap(_torch_load(path), path)


def _torch_load(path: Path):
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{path}: refused: the file holds pickled objects other than tensors and plain "
                         f"containers, and only weights_only loading is allowed ({first})") from None
    except Exception as exc:  # corrupt zip, truncated file, not a torch file at all
        raise ModelError(f"{path}: cannot read as a PyTorch weights file: {type(exc).__name__}: {exc}") from None


def _unwrap(obj, source) -> dict:
    """The state_dict inside a loaded object: the object itself or its 'state_dict' / 'model' entry;
    a 'module.' (DataParallel) or '_orig_mod.' (torch.compile) prefix on every key is removed."""
    for _ in range(3):
        if not isinstance(obj, Mapping) or all(isinstance(v, torch.Tensor) for v in obj.values()):
            break
        inner = next((obj[k] for k in ("state_dict", "model", "model_state_dict")
                      if isinstance(obj.get(k), Mapping)), None)
        if inner is None:
            break
        obj = inner
    if not isinstance(obj, Mapping) or not obj:
        raise ModelError(f"{source}: no state_dict found (got {type(obj).__name__})")
    others = [str(k) for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if others:
        raise ModelError(f"{source}: not a state_dict: {len(others)} entr(y/ies) are not tensors: {listing(others)}")
    state = {str(k): v for k, v in obj.items()}
    for wrapper in ("module.", "_orig_mod."):
        if all(k.startswith(wrapper) for k in state):
            state = {k[len(wrapper):]: v for k, v in state.items()}
    return state


def _read_safetensors(path: Path) -> dict:
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device="cpu")
    except Exception as exc:
        raise ModelError(f"{path}: cannot read as safetensors: {type(exc).__name__}: {exc}") from None


# --- cards and saving ------------------------------------------------------------------------------------

def card_path(path: str | os.PathLike) -> Path:
    """The card beside a weights file: same stem, ``.json``."""
    return Path(path).with_suffix(".json")


def _find_card(path: Path) -> dict | None:
    """The card of a weights file (the JSON beside it, else the safetensors metadata), None if none."""
    json_path = path if path.suffix == ".json" else card_path(path)
    if json_path.is_file():
        try:
            card = json.loads(json_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelError(f"{json_path}: unreadable model card: {exc}") from None
        source = json_path
    elif path.suffix == ".safetensors" and path.is_file():
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                text = (f.metadata() or {}).get(_CARD_METADATA_KEY)
        except Exception as exc:
            raise ModelError(f"{path}: cannot read as safetensors: {exc}") from None
        if text is None:
            return None
        try:
            card = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelError(f"{path}: unreadable model card in metadata: {exc}") from None
        source = path
    else:
        return None
    _validate_card(card, source)
    return card


def load_card(path: str | os.PathLike, missing_ok: bool = False) -> dict | None:
    """The card of a weights file (``x.safetensors`` -> ``x.json``; a ``.json`` path is read directly).
    Raises ModelError when it is malformed, and when there is none unless ``missing_ok`` (then None)."""
    path = Path(path)
    card = _find_card(path)
    if card is None and missing_ok:
        return None
    if card is None:
        raise ModelError(f"{card_path(path)}: no model card beside {path.name}")
    return card


def _validate_card(card, source) -> None:
    def bad(what: str):
        raise ModelError(f"{source}: model card: {what}")

    if not isinstance(card, dict):
        bad(f"expected a JSON object, got {type(card).__name__}")
    for key in ("variant", "input_size", "rgb_order", "scale", "radar"):
        if key not in card:
            bad(f"missing '{key}'")
    size = card["input_size"]
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        bad(f"input_size must be [H, W] positive integers, got {size!r}")
    if card["rgb_order"] not in ("rgb", "bgr"):
        bad(f"rgb_order must be 'rgb' or 'bgr', got {card['rgb_order']!r}")
    if card.get("resize", "keep_aspect") not in RESIZE_MODES:
        bad(f"resize must be one of {', '.join(repr(m) for m in RESIZE_MODES)}, got {card['resize']!r}")
    if not is_finite_number(card["scale"]) or card["scale"] <= 0:  # JSON reads NaN and Infinity too
        bad(f"scale must be a positive number, got {card['scale']!r}")
    mean, std = card.get("mean"), card.get("std")
    if (mean is None) != (std is None):
        bad("mean and std must both be given or both be null")
    for name, v in (("mean", mean), ("std", std)):
        if v is not None and not (isinstance(v, list) and len(v) == 3 and all(is_finite_number(x) for x in v)):
            bad(f"{name} must be three finite numbers or null, got {v!r}")
    if std is not None and any(x < 1e-6 for x in std):  # 0 in float32 below ~1e-45: inputs of inf
        bad(f"std must be 1e-6 or more, got {std!r}")
    if not isinstance(card["radar"], bool):
        bad(f"radar must be true or false, got {card['radar']!r}")
    if "architecture" in card and not (isinstance(card["architecture"], dict)
                                       and isinstance(card["architecture"].get("class"), str)):
        bad(f"architecture must be an object naming its class, got {card['architecture']!r}")


_DTYPES = {"float32": torch.float32, "fp32": torch.float32, "float16": torch.float16, "fp16": torch.float16,
           "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}


def save_model(model: nn.Module, path: str | os.PathLike, card: dict | None = None,
               dtype: torch.dtype | str = torch.float32) -> Path:
    """Write ``path`` (.safetensors) and its card ``path.with_suffix('.json')``, each atomically.

    The card is ``model.default_card`` updated with ``card`` (e.g. training facts), plus the model's
    ``architecture`` (so :func:`load_model` rebuilds it) and the stored ``dtype``. ``dtype`` float16 or
    bfloat16 halves the file; integer buffers stay as they are. Returns the weights path.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ModelError(f"{path}: model files must end in .safetensors")
    if isinstance(dtype, str):
        if dtype not in _DTYPES:
            raise ModelError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        dtype = _DTYPES[dtype]
    if dtype not in (torch.float32, torch.float16, torch.bfloat16):
        raise ModelError(f"dtype must be float32, float16 or bfloat16, got {dtype}")
    architecture = getattr(model, "architecture", None)
    if not isinstance(architecture, dict):
        raise ModelError(f"cannot save a {type(model).__name__}: it has no architecture to rebuild it from")
    full = {**dict(getattr(model, "default_card", {}) or {}), **dict(card or {})}
    full.update(format=CARD_FORMAT, format_version=CARD_VERSION, architecture=architecture,
                dtype=str(dtype).removeprefix("torch."))
    _validate_card(full, path)
    try:
        text = json.dumps(full, indent=1)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{path}: the card is not JSON-serialisable: {exc}") from None
    tensors = {k: (v.detach().to("cpu", dtype) if v.is_floating_point() else v.detach().cpu()).contiguous()
               for k, v in model.state_dict().items()}

    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    json_path = card_path(path)
    tmp_weights, tmp_card = path.with_name(f".{path.name}.tmp"), json_path.with_name(f".{json_path.name}.tmp")
    try:
        save_file(tensors, str(tmp_weights), metadata={"format": "pt", _CARD_METADATA_KEY: text})
        os.chmod(tmp_weights, 0o644)  # safetensors creates it owner-only
        tmp_card.write_text(text + "\n")
        os.replace(tmp_weights, path)
        os.replace(tmp_card, json_path)
    finally:
        for tmp in (tmp_weights, tmp_card):
            tmp.unlink(missing_ok=True)
    return path


__all__ = ["infer_architecture", "infer_mit_variant", "load_card", "load_model", "load_state_dict_strict",
           "model_from_state_dict", "save_model"]
