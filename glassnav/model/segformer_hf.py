"""The original code's RGB-only baseline: transformers' ``SegformerForSemanticSegmentation`` with one label.

The original evaluates its RGB-only SegFormer as that class (``nvidia/segformer-b2-finetuned-ade-512-512``
re-headed with ``num_labels=1``) and saves its ``model.state_dict()``. Its decode head differs from
GlassFormer's decoder, so it is its own module here, with the same parameter names as the 4.x class
(``segformer.encoder.*``, ``decode_head.linear_c.{s}.proj``, ``decode_head.linear_fuse``,
``decode_head.batch_norm``, ``decode_head.classifier``); a 5.x file (``segformer.stages.*``,
``decode_head.linear_projections.*``) is renamed on loading (:mod:`glassnav.model.keys`).

``forward(rgb, radar_mask=None)`` returns the logits the original evaluation scores: the head's logits
at stage 0's size (1/4 of the input), resized bilinearly (align_corners=False) to the input size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from glassnav.model.glassformer import (MODEL_CLASSES, REFERENCE_INPUT, SegFormerRGB, _make, register_model)
from glassnav.model.mit import MixTransformer

#: transformers' ``decoder_hidden_size`` of the published SegFormer configs: 256 for B0 / B1, 768 above.
HF_DECODER_WIDTH = {"b0": 256, "b1": 256, "b2": 768, "b3": 768, "b4": 768, "b5": 768}
#: transformers' ``classifier_dropout_prob`` (active in training only).
CLASSIFIER_DROPOUT = 0.1


class _TokenLinear(nn.Module):
    """One stage's projection, named as transformers names it (``linear_c.{s}.proj``)."""

    def __init__(self, channels: int, width: int):
        super().__init__()
        self.proj = nn.Linear(channels, width)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        b, _, h, w = feature.shape
        return self.proj(feature.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(b, -1, h, w)


class SegFormerDecodeHead(nn.Module):
    """transformers' all-MLP decode head: per stage Linear(C_s, width), bilinear resize to stage 0's
    size, concatenation with the deepest stage first, 1x1 ``linear_fuse`` without bias, BatchNorm (eps
    1e-5), ReLU, dropout, 1x1 ``classifier``."""

    def __init__(self, hidden_sizes: tuple[int, ...], width: int, num_labels: int = 1):
        super().__init__()
        self.linear_c = nn.ModuleList(_TokenLinear(c, width) for c in hidden_sizes)
        self.linear_fuse = nn.Conv2d(len(hidden_sizes) * width, width, 1, bias=False)
        self.batch_norm = nn.BatchNorm2d(width)
        self.dropout = nn.Dropout(CLASSIFIER_DROPOUT)
        self.classifier = nn.Conv2d(width, num_labels, 1)

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        size = features[0].shape[-2:]
        maps = [F.interpolate(linear(f), size=size, mode="bilinear", align_corners=False)
                for f, linear in zip(features, self.linear_c)]
        x = torch.relu(self.batch_norm(self.linear_fuse(torch.cat(maps[::-1], dim=1))))
        return self.classifier(self.dropout(x))


class SegFormerHF(nn.Module):
    """MiT encoder + transformers' decode head, one label: ``forward(rgb, radar_mask=None) -> (B, 1, H, W)``
    logits; a mask is accepted and ignored, as by :class:`SegFormerRGB`."""

    def __init__(self, encoder: str = "b2", decoder_width: int | None = None, drop_path_rate: float = 0.1):
        super().__init__()
        self.segformer = MixTransformer(encoder, drop_path_rate=drop_path_rate)
        name = self.segformer.config.name
        self.decoder_width = int(decoder_width if decoder_width is not None else HF_DECODER_WIDTH[name])
        self.decode_head = SegFormerDecodeHead(self.segformer.hidden_sizes, self.decoder_width)
        self.default_card: dict = {}

    @property
    def encoder(self) -> MixTransformer:
        """The MiT, as ``model.encoder`` of every other variant (its parameters are ``segformer.*``)."""
        return self.segformer

    def forward(self, rgb: torch.Tensor, radar_mask: torch.Tensor | None = None) -> torch.Tensor:
        SegFormerRGB._check_rgb(rgb)
        logits = self.decode_head(self.segformer(rgb))
        return F.interpolate(logits, size=rgb.shape[-2:], mode="bilinear", align_corners=False)

    @property
    def architecture(self) -> dict:
        return {"class": type(self).__name__, "encoder": self.segformer.config.name,
                "decoder_width": self.decoder_width}

    @torch.inference_mode()
    def predict(self, rgb: torch.Tensor, radar_mask: torch.Tensor | None = None) -> torch.Tensor:
        self.eval()
        return self(rgb, radar_mask)


MODEL_CLASSES["SegFormerHF"] = SegFormerHF


def _hf(encoder: str, **kwargs) -> SegFormerHF:
    return _make(SegFormerHF, f"segformer_hf_{encoder}", encoder, REFERENCE_INPUT, **kwargs)


@register_model
def segformer_hf_b0(**kwargs):
    return _hf("b0", **kwargs)


@register_model
def segformer_hf_b1(**kwargs):
    return _hf("b1", **kwargs)


@register_model
def segformer_hf_b2(**kwargs):
    """The original code's RGB-only baseline (``SegformerForSemanticSegmentation``, MiT-B2, one label)."""
    return _hf("b2", **kwargs)


@register_model
def segformer_hf_b3(**kwargs):
    return _hf("b3", **kwargs)


@register_model
def segformer_hf_b4(**kwargs):
    return _hf("b4", **kwargs)


@register_model
def segformer_hf_b5(**kwargs):
    return _hf("b5", **kwargs)
