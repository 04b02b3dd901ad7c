"""Key names of the three encoder weight schemes, mapped to ours.

Our names ("hf4") are transformers 4.x ``SegformerModel``'s for the encoder (``encoder.patch_embeddings.
{s}``, ``encoder.block.{s}.{j}``, ``encoder.layer_norm.{s}``) and the original GlassFormer's around it.
transformers 5.x uses ``stages.{s}...``; NVlabs ``mit_b*.pth`` uses ``patch_embed{s+1}``,
``block{s+1}.{j}`` with key and value fused in ``attn.kv`` (2C, C), first half K, and ``norm{s+1}``.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping

import torch

from glassnav.errors import ModelError

log = logging.getLogger(__name__)


#: Block-level names, (ours = transformers 4.x, transformers 5.x), inside ``stages.{s}.blocks.{j}``.
_HF5_BLOCK = (
    ("layer_norm_1", "layernorm_before"),
    ("attention.self.query", "attention.q_proj"),
    ("attention.self.key", "attention.k_proj"),
    ("attention.self.value", "attention.v_proj"),
    ("attention.self.sr", "attention.sequence_reduction.sequence_reduction"),
    ("attention.self.layer_norm", "attention.sequence_reduction.layer_norm"),
    ("attention.output.dense", "attention.o_proj"),
    ("layer_norm_2", "layernorm_after"),
    ("mlp.dense1", "mlp.fc1"),
    ("mlp.dwconv.dwconv", "mlp.dwconv.dwconv"),
    ("mlp.dense2", "mlp.fc2"),
)
#: Block-level names, (ours, NVlabs), inside ``block{s+1}.{j}``; key + value are the fused ``attn.kv``.
_NVLABS_BLOCK = (
    ("layer_norm_1", "norm1"),
    ("attention.self.query", "attn.q"),
    ("attention.self.sr", "attn.sr"),
    ("attention.self.layer_norm", "attn.norm"),
    ("attention.output.dense", "attn.proj"),
    ("layer_norm_2", "norm2"),
    ("mlp.dense1", "mlp.fc1"),
    ("mlp.dwconv.dwconv", "mlp.dwconv.dwconv"),
    ("mlp.dense2", "mlp.fc2"),
)
_OURS_PATCH = re.compile(r"^encoder\.patch_embeddings\.(\d+)\.(proj|layer_norm)\.(\w+)$")
_OURS_BLOCK = re.compile(r"^encoder\.block\.(\d+)\.(\d+)\.(.+)\.(\w+)$")
_OURS_NORM = re.compile(r"^encoder\.layer_norm\.(\d+)\.(\w+)$")
_HF5_PATCH = re.compile(r"^stages\.(\d+)\.patch_embeddings\.(proj|layer_norm)\.(\w+)$")
_HF5_BLOCK_RE = re.compile(r"^stages\.(\d+)\.blocks\.(\d+)\.(.+)\.(\w+)$")
_HF5_NORM = re.compile(r"^stages\.(\d+)\.layer_norm\.(\w+)$")
_NV_PATCH = re.compile(r"^patch_embed(\d+)\.(proj|norm)\.(\w+)$")
_NV_BLOCK = re.compile(r"^block(\d+)\.(\d+)\.(.+)\.(\w+)$")
_NV_NORM = re.compile(r"^norm(\d+)\.(\w+)$")

#: Classifier / segmentation heads that ship with encoder weights and are not part of the encoder.
IGNORED_HEADS = ("head.", "classifier.", "decode_head.", "auxiliary_head.")


def unique_keys(pairs) -> dict:
    """A dict of ``(key, value)`` pairs; ModelError when two renamed keys land on one name (a file
    holding the same weight under two namings, 4.x and 5.x say), which would drop one silently."""
    out, twice = {}, []
    for key, value in pairs:
        if key in out:
            twice.append(key)
        out[key] = value
    if twice:
        raise ModelError(f"{len(twice)} weight(s) appear twice under different key names (two namings in one "
                         f"file?): {listing(twice)}")
    return out


def _translate(state_dict: Mapping[str, torch.Tensor], key_fn, strict: bool, scheme: str) -> dict:
    pairs, unknown = [], []
    for key, value in state_dict.items():
        new = key_fn(key)
        if new is None:
            unknown.append(key)
            new = key  # kept, so a loader reports it as unexpected
        pairs.append((new, value))
    if strict and unknown:
        raise ModelError(f"{len(unknown)} key(s) are not {scheme} encoder keys: {listing(unknown)}")
    return unique_keys(pairs)


def hf5_key_to_hf4(key: str) -> str | None:
    """One transformers 5.x ``SegformerModel`` key -> ours (4.x); None when it is not an encoder key."""
    if m := _HF5_PATCH.match(key):
        return f"encoder.patch_embeddings.{m[1]}.{m[2]}.{m[3]}"
    if m := _HF5_NORM.match(key):
        return f"encoder.layer_norm.{m[1]}.{m[2]}"
    if (m := _HF5_BLOCK_RE.match(key)) and (ours := _FROM_HF5.get(m[3])):
        return f"encoder.block.{m[1]}.{m[2]}.{ours}.{m[4]}"
    return None


def hf4_key_to_hf5(key: str) -> str | None:
    """Ours (transformers 4.x) -> the 5.x name; None when it is not an encoder key."""
    if m := _OURS_PATCH.match(key):
        return f"stages.{m[1]}.patch_embeddings.{m[2]}.{m[3]}"
    if m := _OURS_NORM.match(key):
        return f"stages.{m[1]}.layer_norm.{m[2]}"
    if (m := _OURS_BLOCK.match(key)) and (hf5 := _TO_HF5.get(m[3])):
        return f"stages.{m[1]}.blocks.{m[2]}.{hf5}.{m[4]}"
    return None


_TO_HF5 = dict(_HF5_BLOCK)
_FROM_HF5 = {hf5: ours for ours, hf5 in _HF5_BLOCK}
_TO_NV = dict(_NVLABS_BLOCK)
_FROM_NV = {nv: ours for ours, nv in _NVLABS_BLOCK}


def hf5_to_hf4(state_dict: Mapping[str, torch.Tensor], strict: bool = True) -> dict:
    """A transformers 5.x ``SegformerModel`` state_dict -> our MixTransformer's (4.x names).
    Unknown keys raise ModelError when ``strict``, else pass through unchanged."""
    return _translate(state_dict, hf5_key_to_hf4, strict, "transformers 5.x")


def hf4_to_hf5(state_dict: Mapping[str, torch.Tensor], strict: bool = True) -> dict:
    """Ours (4.x names) -> transformers 5.x names."""
    return _translate(state_dict, hf4_key_to_hf5, strict, "transformers 4.x")


def nvlabs_to_hf4(state_dict: Mapping[str, torch.Tensor], strict: bool = True) -> dict:
    """An NVlabs ``mit_b*.pth`` state_dict (classifier ``head.*`` removed) -> ours; ``attn.kv`` (2C, ...)
    is split into key (first half) and value (second half)."""
    out, unknown = {}, []
    for key, value in state_dict.items():
        if m := _NV_PATCH.match(key):
            part = "proj" if m[2] == "proj" else "layer_norm"
            out[f"encoder.patch_embeddings.{int(m[1]) - 1}.{part}.{m[3]}"] = value
        elif m := _NV_NORM.match(key):
            out[f"encoder.layer_norm.{int(m[1]) - 1}.{m[2]}"] = value
        elif (m := _NV_BLOCK.match(key)) and m[3] == "attn.kv":
            prefix = f"encoder.block.{int(m[1]) - 1}.{m[2]}.attention.self"
            k, v = value.chunk(2, dim=0)
            out[f"{prefix}.key.{m[4]}"], out[f"{prefix}.value.{m[4]}"] = k.clone(), v.clone()
        elif (m := _NV_BLOCK.match(key)) and (ours := _FROM_NV.get(m[3])):
            out[f"encoder.block.{int(m[1]) - 1}.{m[2]}.{ours}.{m[4]}"] = value
        else:
            unknown.append(key)
            out[key] = value
    if strict and unknown:
        raise ModelError(f"{len(unknown)} key(s) are not NVlabs MiT keys: {listing(unknown)}")
    return out


def hf4_to_nvlabs(state_dict: Mapping[str, torch.Tensor], strict: bool = True) -> dict:
    """Ours -> NVlabs names, key and value fused back into ``attn.kv`` (K first)."""
    out, unknown, pending = {}, [], {}
    for key, value in state_dict.items():
        if m := _OURS_PATCH.match(key):
            part = "proj" if m[2] == "proj" else "norm"
            out[f"patch_embed{int(m[1]) + 1}.{part}.{m[3]}"] = value
        elif m := _OURS_NORM.match(key):
            out[f"norm{int(m[1]) + 1}.{m[2]}"] = value
        elif (m := _OURS_BLOCK.match(key)) and m[3] in ("attention.self.key", "attention.self.value"):
            fused = f"block{int(m[1]) + 1}.{m[2]}.attn.kv.{m[4]}"
            halves = pending.setdefault(fused, {})
            halves[m[3].rsplit(".", 1)[1]] = value
            out.setdefault(fused, None)  # keeps the key order
            if len(halves) == 2:
                out[fused] = torch.cat([halves["key"], halves["value"]], dim=0)
        elif (m := _OURS_BLOCK.match(key)) and (nv := _TO_NV.get(m[3])):
            out[f"block{int(m[1]) + 1}.{m[2]}.{nv}.{m[4]}"] = value
        else:
            unknown.append(key)
            out[key] = value
    unpaired = [k for k, v in out.items() if v is None]
    if unpaired:
        raise ModelError(f"key and value must come in pairs to fuse into attn.kv: {listing(unpaired)}")
    if strict and unknown:
        raise ModelError(f"{len(unknown)} key(s) are not encoder keys: {listing(unknown)}")
    return out


#: (scheme, regex whose group 1 is the prefix in front of the encoder's keys)
_ANCHORS = (
    ("nvlabs", re.compile(r"^(.*?)patch_embed1\.proj\.weight$")),
    ("hf5", re.compile(r"^(.*?)stages\.0\.patch_embeddings\.proj\.weight$")),
    ("hf4", re.compile(r"^(.*?)patch_embeddings\.0\.proj\.weight$")),
)
_FULL_MODEL_PREFIXES = ("radar_attn.", "mlps.", "fuse.")


def detect_scheme(state_dict: Mapping[str, torch.Tensor]) -> tuple[str, str]:
    """Which naming a state_dict uses: ("glassformer", "") for a whole GlassFormer / SegFormerRGB (its
    encoder in 4.x or 5.x names), else (scheme, prefix) for encoder-only weights, scheme "hf4", "hf5" or
    "nvlabs" and prefix what stands in front of the encoder's own names (e.g. "segformer.encoder.",
    "encoder.", "backbone." or ""). Raises ModelError when no scheme fits."""
    keys = list(state_dict)
    if any(k.startswith(_FULL_MODEL_PREFIXES) for k in keys):
        return "glassformer", ""
    found = {(scheme, m[1]) for k in keys for scheme, rx in _ANCHORS if (m := rx.match(k))}
    if len(found) != 1:
        what = "no" if not found else f"{len(found)} conflicting ({sorted(found)})"
        raise ModelError(f"unrecognised weights: {what} known key scheme(s) (GlassFormer, transformers 4.x/5.x "
                         f"SegformerModel, NVlabs mit_b*); first keys: {listing(keys, 5)}")
    return found.pop()


#: A decode-head projection of transformers' SegformerForSemanticSegmentation: 4.x ``linear_c``, 5.x
#: ``linear_projections``.
_HF_HEAD = re.compile(r"^decode_head\.(linear_c|linear_projections)\.(\d+)\.proj\.(weight|bias)$")


def has_hf_decode_head(state_dict: Mapping[str, torch.Tensor]) -> bool:
    """Whether a state_dict holds transformers' SegFormer decode head (any number of labels)."""
    return any(_HF_HEAD.match(k) for k in state_dict)


def is_hf_segmentation(state_dict: Mapping[str, torch.Tensor]) -> bool:
    """Whether a state_dict is a whole transformers ``SegformerForSemanticSegmentation`` with one label,
    as the original code saves its RGB-only baseline. (With more labels, e.g. an ADE20k model, only its
    encoder loads as a model; training a ``segformer_hf_*`` starts from all of it but the classifier.)"""
    classifier = state_dict.get("decode_head.classifier.weight")
    return (isinstance(classifier, torch.Tensor) and classifier.ndim == 4 and classifier.shape[0] == 1
            and has_hf_decode_head(state_dict))


def hf_segmentation_state_dict(state_dict: Mapping[str, torch.Tensor]) -> dict:
    """A ``SegformerForSemanticSegmentation`` state_dict (4.x or 5.x names) in SegFormerHF's (4.x) names:
    ``segformer.stages.*`` and ``decode_head.linear_projections.*`` renamed; anything unknown kept, for
    the loader to report."""
    encoder = {k[len("segformer."):]: v for k, v in state_dict.items() if k.startswith("segformer.")}
    if any(k.startswith("stages.") for k in encoder):
        encoder = hf5_to_hf4(encoder, strict=False)
    pairs = [(f"segformer.{k}", v) for k, v in encoder.items()]
    for key, value in state_dict.items():
        if not key.startswith("segformer."):
            m = _HF_HEAD.match(key)
            pairs.append((f"decode_head.linear_c.{m[2]}.proj.{m[3]}" if m else key, value))
    return unique_keys(pairs)


def encoder_state_dict(state_dict: Mapping[str, torch.Tensor]) -> tuple[dict, str, list[str]]:
    """Encoder-only weights of any scheme -> (our MixTransformer state_dict, scheme, ignored head keys).
    Keys that are neither encoder nor a known head stay in the result, for the loader to report."""
    scheme, prefix = detect_scheme(state_dict)
    if scheme == "glassformer":
        raise ModelError("this is a whole model, not encoder-only weights")
    inner, outside, ignored = {}, {}, []
    for key, value in state_dict.items():
        if key.startswith(prefix):
            stripped = key[len(prefix):]
            if stripped.startswith(IGNORED_HEADS):
                ignored.append(key)
            else:
                inner[stripped] = value
        elif key.startswith(IGNORED_HEADS) or key.split(".", 1)[-1].startswith(IGNORED_HEADS):
            ignored.append(key)
        else:
            outside[key] = value
    if scheme == "hf4":
        mit = {f"encoder.{k}": v for k, v in inner.items()}
    elif scheme == "hf5":
        mit = hf5_to_hf4(inner, strict=False)
    else:
        mit = nvlabs_to_hf4(inner, strict=False)
    if ignored:
        log.warning("using only the encoder: ignoring %d head key(s) beside it: %s", len(ignored),
                    listing(ignored, 3))
    return unique_keys([*mit.items(), *outside.items()]), scheme, ignored


def model_state_dict(state_dict: Mapping[str, torch.Tensor]) -> dict:
    """A whole GlassFormer / SegFormerRGB state_dict with its encoder in our (4.x) names; a 5.x encoder
    (``encoder.stages.*``) is renamed."""
    encoder = {k[len("encoder."):]: v for k, v in state_dict.items() if k.startswith("encoder.")}
    rest = {k: v for k, v in state_dict.items() if not k.startswith("encoder.")}
    if any(k.startswith("stages.") for k in encoder):
        encoder = hf5_to_hf4(encoder, strict=False)
    return unique_keys([*((f"encoder.{k}", v) for k, v in encoder.items()), *rest.items()])


def listing(items, limit: int = 12) -> str:
    items = list(items)
    shown = ", ".join(str(i) for i in items[:limit])
    return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")
