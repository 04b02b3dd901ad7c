"""GlassFormer: a SegFormer whose deep stages attend to a radar prior mask; and its RGB-only baseline.

Blocks first (RadarAttention), then the models (GlassFormer, SegFormerRGB sharing one decoder), then the
registry and one small factory per variant. Parameter names equal those of a ``model.state_dict()``
saved by the original GlassFormer code (transformers 4.x), so such a file loads with ``strict=True``:
``encoder.encoder.*`` (the MiT), ``radar_attn.{2,3}.*``, ``mlps.{s}``, ``fuse``, ``head``.

Every model carries ``model.default_card``: the preprocessing its weights expect (variant name,
``input_size`` [H, W], ``rgb_order`` "rgb" / "bgr", ``scale``, ``mean`` / ``std`` or None, ``radar``).
``model.architecture`` is what :func:`glassnav.model.checkpoint.save_model` stores to rebuild it.
"""

from __future__ import annotations

import copy
import fnmatch
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from glassnav.errors import InputError, ModelError
from glassnav.model.mit import MixTransformer

#: Channels of the radar encoder inside RadarAttention.
RADAR_CHANNELS = 64
# Stage 0's patch embedding (kernel 7, stride 4, padding 3) must give at least the 8 x 8 tokens its
# key/value reduction (sr 8 in every MiT variant) convolves: (H - 1) // 4 + 1 >= 8.
MIN_INPUT_SIDE = 29


class RadarAttention(nn.Module):
    """Cross-attention from a radar prior mask to one encoder stage's features.

    For features F (B, C, h, w) and a mask (B, 1, H0, W0): the mask is resized bilinearly to (h, w)
    (align_corners=False), encoded by Conv-BN-ReLU-Conv-BN-ReLU (64 channels) and a 1x1 ``radar_proj``
    to E (B, C, h, w); single-head attention with queries from E and keys / values from F,
    softmax(Q K^T * C^-0.5) V, gives ``out``; the result is F + gamma * out (gamma a 0-dim parameter,
    0.1 at init).

    A spatially constant mask gives the same query wherever the radar encoder's 3x3 receptive field
    (5x5 over both convolutions) lies inside the map, so there the module adds one and the same vector;
    the zero padding of the convolutions makes the two outermost rings of cells differ.
    """

    def __init__(self, channels: int, radar_channels: int = RADAR_CHANNELS, gamma: float = 0.1):
        super().__init__()
        self.gamma = nn.Parameter(torch.tensor(float(gamma)))
        self.radar_encoder = nn.Sequential(
            nn.Conv2d(1, radar_channels, 3, padding=1), nn.BatchNorm2d(radar_channels), nn.ReLU(),
            nn.Conv2d(radar_channels, radar_channels, 3, padding=1), nn.BatchNorm2d(radar_channels), nn.ReLU())
        self.radar_proj = nn.Conv2d(radar_channels, channels, 1)
        self.query = nn.Linear(channels, channels)
        self.key = nn.Linear(channels, channels)
        self.value = nn.Linear(channels, channels)
        self.scale = channels ** -0.5

    def attend(self, features: torch.Tensor, radar_mask: torch.Tensor) -> torch.Tensor:
        """The attention output ``out`` (B, C, h, w), before gamma and the residual."""
        b, c, h, w = features.shape
        mask = F.interpolate(radar_mask.to(features.dtype), size=(h, w), mode="bilinear", align_corners=False)
        radar = self.radar_proj(self.radar_encoder(mask))
        f_tokens, e_tokens = features.flatten(2).transpose(1, 2), radar.flatten(2).transpose(1, 2)
        out = F.scaled_dot_product_attention(self.query(e_tokens), self.key(f_tokens), self.value(f_tokens),
                                             scale=self.scale)
        return out.transpose(1, 2).reshape(b, c, h, w)

    def forward(self, features: torch.Tensor, radar_mask: torch.Tensor) -> torch.Tensor:
        return features + self.gamma * self.attend(features, radar_mask)


class _SegFormerBase(nn.Module):
    """MiT encoder + the SegFormer all-MLP decoder with a one-channel head; subclasses add radar."""

    def __init__(self, encoder: str, decoder_width: int, drop_path_rate: float, head_before_resize: bool):
        super().__init__()
        self.encoder = MixTransformer(encoder, drop_path_rate=drop_path_rate)
        self.decoder_width = int(decoder_width)
        self.head_before_resize = bool(head_before_resize)
        self.default_card: dict = {}

    def _build_decoder(self) -> None:
        width = self.decoder_width
        self.mlps = nn.ModuleList(nn.Linear(c, width) for c in self.encoder.hidden_sizes)
        self.fuse = nn.Conv2d(4 * width, width, 1)
        self.head = nn.Conv2d(width, 1, 1)

    def decode(self, features: list[torch.Tensor], out_size: tuple[int, int]) -> torch.Tensor:
        """Stage maps -> logits (B, 1, *out_size).

        As published: per stage a Linear(C_s, width) on the tokens, bilinear resize to stage 0's size,
        concatenation in stage order, the 1x1 ``fuse``, a bilinear resize to ``out_size``, the 1x1
        ``head`` (``head_before_resize=False``). Every step is linear and bilinear weights sum to one,
        so the default (``head_before_resize=True``) computes the same logits in another order: the
        three linear maps of each stage are multiplied into one (C_s -> 1) map applied at the stage's
        own size, and only one channel per stage is resized (see ``stage_logit_maps``).
        """
        if not self.head_before_resize:
            return self._decode_as_published(features, out_size)
        weights, bias = self.stage_logit_maps()
        h0, w0 = features[0].shape[-2:]
        x = bias.reshape(1, 1, 1, 1)
        for s, (feature, weight) in enumerate(zip(features, weights)):
            y = F.conv2d(feature, weight.reshape(1, -1, 1, 1))
            if s > 0:
                y = F.interpolate(y, size=(h0, w0), mode="bilinear", align_corners=False)
            x = x + y
        return F.interpolate(x, size=out_size, mode="bilinear", align_corners=False)

    def stage_logit_maps(self) -> tuple[list[torch.Tensor], torch.Tensor]:
        """The decoder as one linear map per stage: weights (C_s,) and one bias, with
        logits = resize(sum_s resize_0(weight_s . F_s) + bias). weight_s = head . fuse_s . mlps[s]
        where fuse_s is the block of ``fuse``'s input channels that holds stage s."""
        width = self.decoder_width
        head = self.head.weight.reshape(1, width)
        through_fuse = head @ self.fuse.weight.reshape(width, 4 * width)  # (1, 4 * width)
        bias = head @ self.fuse.bias + self.head.bias
        weights = []
        for s, mlp in enumerate(self.mlps):
            block = through_fuse[:, s * width:(s + 1) * width]
            weights.append((block @ mlp.weight).reshape(-1))
            bias = bias + block @ mlp.bias
        return weights, bias.reshape(())

    def _decode_as_published(self, features: list[torch.Tensor], out_size: tuple[int, int]) -> torch.Tensor:
        h0, w0 = features[0].shape[-2:]
        maps = []
        for s, (feature, mlp) in enumerate(zip(features, self.mlps)):
            b, _, h, w = feature.shape
            y = mlp(feature.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(b, -1, h, w)
            if s > 0:  # stage 0 is already at its own size
                y = F.interpolate(y, size=(h0, w0), mode="bilinear", align_corners=False)
            maps.append(y)
        x = self.fuse(torch.cat(maps, dim=1))
        return self.head(F.interpolate(x, size=out_size, mode="bilinear", align_corners=False))

    @staticmethod
    def _check_rgb(rgb: torch.Tensor) -> None:
        if torch.jit.is_tracing():  # ONNX export: shapes are symbolic
            return
        if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[1] != 3:
            raise InputError(f"rgb: expected a (B, 3, H, W) tensor, got {_describe(rgb)}")
        if not rgb.is_floating_point():
            raise InputError(f"rgb: expected a float tensor (scaled as the model card says), got {rgb.dtype}")
        if min(rgb.shape[2:]) < MIN_INPUT_SIDE:  # stage 0's key/value reduction needs 8 x 8 tokens
            raise InputError(f"rgb: expected H and W of at least {MIN_INPUT_SIDE} pixels, got {tuple(rgb.shape[2:])}")

    @property
    def architecture(self) -> dict:
        """What rebuilds this module (stored in saved cards)."""
        return {"class": type(self).__name__, "encoder": self.encoder.config.name,
                "decoder_width": self.decoder_width, "head_before_resize": self.head_before_resize}

    @torch.inference_mode()
    def predict(self, rgb: torch.Tensor, radar_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Logits in inference mode; switches the model to eval mode first."""
        self.eval()
        return self(rgb, radar_mask)


class GlassFormer(_SegFormerBase):
    """SegFormer (MiT encoder + all-MLP decoder) with RadarAttention after stages ``radar_stages``.

    ``forward(rgb (B, 3, H, W) float as given, radar_mask (B, 1, H0, W0)) -> logits (B, 1, H, W)``.

    Where the RadarAttention output goes: the architecture doc lists the stages *in the decoder*
    ("For each stage s (with RadarAttention applied to s = 2, 3): tokens -> mlps.{s}") and the
    original keeps the whole HuggingFace ``SegformerModel`` as its encoder, which runs all four stages
    itself. We read this as: the encoder runs unchanged, and RadarAttention is applied to the returned
    stage-2 and stage-3 hidden states, which then feed only the decoder; stage 3 is computed from the
    *unmodified* stage-2 output. ``radar_feeds_encoder=True`` gives the other reading (stage 2's
    attended output is the input of stage 3) with the same parameters, should a real checkpoint show
    it; it is not the default.
    """

    def __init__(self, encoder: str = "b0", decoder_width: int = 256, radar_stages: tuple[int, ...] = (2, 3),
                 head_before_resize: bool = True, radar_feeds_encoder: bool = False,
                 drop_path_rate: float = 0.1):
        super().__init__(encoder, decoder_width, drop_path_rate, head_before_resize)
        stages = tuple(sorted(int(s) for s in radar_stages))
        if not stages or any(s not in range(4) for s in stages):
            raise ValueError(f"radar_stages must be a non-empty subset of 0..3, got {radar_stages!r}")
        self.radar_stages = stages
        self.radar_feeds_encoder = bool(radar_feeds_encoder)
        self.radar_attn = nn.ModuleDict({str(s): RadarAttention(self.encoder.hidden_sizes[s]) for s in stages})
        self._build_decoder()

    def _radar(self, s: int, feature: torch.Tensor, radar_mask: torch.Tensor) -> torch.Tensor:
        return self.radar_attn[str(s)](feature, radar_mask) if s in self.radar_stages else feature

    def forward(self, rgb: torch.Tensor, radar_mask: torch.Tensor) -> torch.Tensor:
        self._check_rgb(rgb)
        if not torch.jit.is_tracing():
            if (not isinstance(radar_mask, torch.Tensor) or radar_mask.ndim != 4 or radar_mask.shape[1] != 1
                    or radar_mask.shape[0] not in (1, rgb.shape[0])):
                raise InputError(f"radar_mask: expected a ({rgb.shape[0]}, 1, H0, W0) tensor (or one mask "
                                 f"for the batch, (1, 1, H0, W0)), got {_describe(radar_mask)}")
            radar_mask = radar_mask.expand(rgb.shape[0], -1, -1, -1)  # one mask for the batch broadcasts
        if self.radar_feeds_encoder:
            features = self.encoder(rgb, stage_hook=lambda s, f: self._radar(s, f, radar_mask))
        else:
            features = [self._radar(s, f, radar_mask) for s, f in enumerate(self.encoder(rgb))]
        return self.decode(features, rgb.shape[-2:])

    @property
    def architecture(self) -> dict:
        return {**super().architecture, "radar_stages": list(self.radar_stages),
                "radar_feeds_encoder": self.radar_feeds_encoder}


class SegFormerRGB(_SegFormerBase):
    """The RGB-only baseline: GlassFormer's encoder and decoder, no RadarAttention.
    ``forward(rgb, radar_mask=None)`` accepts and ignores a mask, so it is a drop-in replacement."""

    def __init__(self, encoder: str = "b0", decoder_width: int = 256, head_before_resize: bool = True,
                 drop_path_rate: float = 0.1):
        super().__init__(encoder, decoder_width, drop_path_rate, head_before_resize)
        self._build_decoder()

    def forward(self, rgb: torch.Tensor, radar_mask: torch.Tensor | None = None) -> torch.Tensor:
        self._check_rgb(rgb)
        return self.decode(self.encoder(rgb), rgb.shape[-2:])


def _describe(x) -> str:
    return f"{x.dtype} tensor of shape {tuple(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__


MODEL_CLASSES: dict[str, type[_SegFormerBase]] = {"GlassFormer": GlassFormer, "SegFormerRGB": SegFormerRGB}


def build_from_architecture(architecture: dict) -> _SegFormerBase:
    """A fresh model from a saved card's ``architecture`` dict (see ``model.architecture``)."""
    arch = dict(architecture)
    cls = MODEL_CLASSES.get(arch.pop("class", None))
    if cls is None:
        raise ModelError(f"architecture class must be one of {sorted(MODEL_CLASSES)}, got {architecture!r}")
    try:
        return cls(**arch)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"cannot build {cls.__name__} from {architecture!r}: {exc}") from None


# --- registry -----------------------------------------------------------------------------------------

_REGISTRY: dict[str, Callable[..., _SegFormerBase]] = {}


def register_model(fn: Callable[..., _SegFormerBase]) -> Callable[..., _SegFormerBase]:
    """Register a factory under its function name."""
    _REGISTRY[fn.__name__] = fn
    return fn


def create_model(name: str, **kwargs) -> _SegFormerBase:
    """Build a registered variant; ``kwargs`` override the factory's defaults (e.g. ``decoder_width``)."""
    if name not in _REGISTRY:
        raise ModelError(f"unknown model {name!r}; registered: {', '.join(list_models())}")
    return _REGISTRY[name](**kwargs)


def list_models(pattern: str = "*") -> list[str]:
    """Registered model names matching a shell-style pattern, sorted."""
    return sorted(n for n in _REGISTRY if fnmatch.fnmatchcase(n, pattern))


#: Preprocessing of the original weights as they were trained: RGB scaled by 1/255, no mean/std, the
#: longest side to 402 and zero padding to 402 x 402, centred. (The reference's real-time node feeds BGR
#: and squeezes frames square; glassnav does neither.)
REFERENCE_INPUT = dict(input_size=[402, 402], rgb_order="rgb", scale=1 / 255, mean=None, std=None,
                       resize="letterbox")
#: Our CPU-fast variants, trained from scratch: RGB scaled by 1/255, no mean/std (nothing pretrained
#: to match), 192 x 256 (H x W, 4:3 like the camera, multiples of 32).
FAST_INPUT = dict(input_size=[192, 256], rgb_order="rgb", scale=1 / 255, mean=None, std=None)


def _make(cls: type[_SegFormerBase], name: str, encoder: str, card: dict, **kwargs) -> _SegFormerBase:
    model = cls(encoder=encoder, **kwargs)
    model.default_card = {"variant": name, **copy.deepcopy(card), "radar": cls is GlassFormer}
    return model


@register_model
def glassformer_b0(**kwargs):
    return _make(GlassFormer, "glassformer_b0", "b0", REFERENCE_INPUT, **kwargs)


@register_model
def glassformer_b1(**kwargs):
    return _make(GlassFormer, "glassformer_b1", "b1", REFERENCE_INPUT, **kwargs)


@register_model
def glassformer_b2(**kwargs):
    """The published GlassFormer."""
    return _make(GlassFormer, "glassformer_b2", "b2", REFERENCE_INPUT, **kwargs)


@register_model
def glassformer_b3(**kwargs):
    return _make(GlassFormer, "glassformer_b3", "b3", REFERENCE_INPUT, **kwargs)


@register_model
def glassformer_b4(**kwargs):
    return _make(GlassFormer, "glassformer_b4", "b4", REFERENCE_INPUT, **kwargs)


@register_model
def glassformer_b5(**kwargs):
    return _make(GlassFormer, "glassformer_b5", "b5", REFERENCE_INPUT, **kwargs)


@register_model
def glassformer_b0_fast(**kwargs):
    """Our CPU default: B0 encoder, 128-wide decoder, 192 x 256 input."""
    return _make(GlassFormer, "glassformer_b0_fast", "b0", FAST_INPUT, **{"decoder_width": 128, **kwargs})


@register_model
def segformer_rgb_b0(**kwargs):
    return _make(SegFormerRGB, "segformer_rgb_b0", "b0", REFERENCE_INPUT, **kwargs)


@register_model
def segformer_rgb_b1(**kwargs):
    return _make(SegFormerRGB, "segformer_rgb_b1", "b1", REFERENCE_INPUT, **kwargs)


@register_model
def segformer_rgb_b2(**kwargs):
    """GlassFormer-B2 without RadarAttention (its decoder); the original code's own baseline, with
    transformers' decode head, is ``segformer_hf_b2``."""
    return _make(SegFormerRGB, "segformer_rgb_b2", "b2", REFERENCE_INPUT, **kwargs)


@register_model
def segformer_rgb_b3(**kwargs):
    return _make(SegFormerRGB, "segformer_rgb_b3", "b3", REFERENCE_INPUT, **kwargs)


@register_model
def segformer_rgb_b4(**kwargs):
    return _make(SegFormerRGB, "segformer_rgb_b4", "b4", REFERENCE_INPUT, **kwargs)


@register_model
def segformer_rgb_b5(**kwargs):
    return _make(SegFormerRGB, "segformer_rgb_b5", "b5", REFERENCE_INPUT, **kwargs)


@register_model
def segformer_rgb_b0_fast(**kwargs):
    """RGB-only twin of glassformer_b0_fast."""
    return _make(SegFormerRGB, "segformer_rgb_b0_fast", "b0", FAST_INPUT, **{"decoder_width": 128, **kwargs})


__all__ = ["GlassFormer", "RadarAttention", "SegFormerRGB", "build_from_architecture", "create_model",
           "list_models", "register_model"]
