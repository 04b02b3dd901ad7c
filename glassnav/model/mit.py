"""Mix Transformer (MiT), the SegFormer encoder, in plain PyTorch.

Blocks first (patch embedding, efficient self-attention, Mix-FFN, the transformer block), then the
encoder. Module and parameter names follow HuggingFace transformers 4.x ``SegformerModel``, so
``MixTransformer().state_dict()`` has exactly that model's keys (``encoder.patch_embeddings.{s}.*``,
``encoder.block.{s}.{j}.*``, ``encoder.layer_norm.{s}.*``) and a GlassFormer checkpoint, which holds the
encoder under ``encoder.``, loads without renaming. Other naming schemes are mapped in
:mod:`glassnav.model.checkpoint`.

Numerics follow the HuggingFace layout: every LayerNorm has eps 1e-5 (NVlabs used 1e-6 inside the
blocks), GELU is the exact erf form, attention scores are scaled by (C / heads) ** -0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

#: LayerNorm eps of the HuggingFace SegFormer (torch's default).
LN_EPS = 1e-5


@dataclass(frozen=True)
class MiTConfig:
    """One Mix Transformer variant: per-stage widths, block counts, heads and sequence-reduction ratios."""

    name: str
    hidden_sizes: tuple[int, int, int, int]
    depths: tuple[int, int, int, int]
    num_heads: tuple[int, int, int, int] = (1, 2, 5, 8)
    sr_ratios: tuple[int, int, int, int] = (8, 4, 2, 1)
    patch_sizes: tuple[int, int, int, int] = (7, 3, 3, 3)
    strides: tuple[int, int, int, int] = (4, 2, 2, 2)
    mlp_ratio: int = 4
    in_channels: int = 3
    #: Encoder parameters in millions as published (the architecture table); tests compare with it.
    params_m: float = 0.0


_WIDE = (64, 128, 320, 512)

#: The published variants, B0..B5.
MIT_VARIANTS: dict[str, MiTConfig] = {
    "b0": MiTConfig("b0", (32, 64, 160, 256), (2, 2, 2, 2), params_m=3.32),
    "b1": MiTConfig("b1", _WIDE, (2, 2, 2, 2), params_m=13.15),
    "b2": MiTConfig("b2", _WIDE, (3, 4, 6, 3), params_m=24.20),
    "b3": MiTConfig("b3", _WIDE, (3, 4, 18, 3), params_m=44.07),
    "b4": MiTConfig("b4", _WIDE, (3, 8, 27, 3), params_m=60.84),
    "b5": MiTConfig("b5", _WIDE, (3, 6, 40, 3), params_m=81.44),
}


def mit_config(variant: str | MiTConfig) -> MiTConfig:
    """A variant by name: "b2", "B2", "mit_b2" or "mit-b2" all give B2; a MiTConfig passes through."""
    if isinstance(variant, MiTConfig):
        return variant
    key = str(variant).lower().removeprefix("mit").lstrip("_-")
    if key not in MIT_VARIANTS:
        raise ValueError(f"unknown MiT variant {variant!r}; known: {', '.join(MIT_VARIANTS)}")
    return MIT_VARIANTS[key]


def _tokens_to_map(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, h*w, C) tokens -> (B, C, h, w)."""
    return x.transpose(1, 2).reshape(x.shape[0], x.shape[2], h, w)


def _map_to_tokens(x: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) -> (B, h*w, C) tokens."""
    return x.flatten(2).transpose(1, 2)


def _conv_on_tokens(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """``conv`` on a token grid from ``_tokens_to_map`` (a channels-last view, no copy). The weight is
    given channels-last too: oneDNN then keeps the layout instead of converting the input, which makes
    the depthwise convolutions up to 20x faster on a CPU. The same numbers as ``conv(x)``."""
    weight = conv.weight.to(memory_format=torch.channels_last)
    return F.conv2d(x, weight, conv.bias, conv.stride, conv.padding, conv.dilation, conv.groups)


class DropPath(nn.Module):
    """Stochastic depth: during training drop a residual branch per sample with probability ``p``."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


class OverlapPatchEmbed(nn.Module):
    """Conv2d(k, stride, padding k // 2) then LayerNorm over channels; returns tokens and the grid size."""

    def __init__(self, in_channels: int, channels: int, kernel: int, stride: int):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, channels, kernel, stride, padding=kernel // 2)
        self.layer_norm = nn.LayerNorm(channels, eps=LN_EPS)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
        x = self.proj(x)
        h, w = x.shape[-2:]
        return self.layer_norm(_map_to_tokens(x)), h, w


class EfficientSelfAttention(nn.Module):
    """Multi-head self-attention whose keys and values come from a sequence shrunk by ``sr_ratio``
    (a strided Conv2d on the token grid, then LayerNorm) when ``sr_ratio > 1``."""

    def __init__(self, channels: int, num_heads: int, sr_ratio: int):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"channels {channels} not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.query = nn.Linear(channels, channels)
        self.key = nn.Linear(channels, channels)
        self.value = nn.Linear(channels, channels)
        self.sr_ratio = sr_ratio
        if sr_ratio > 1:
            self.sr = nn.Conv2d(channels, channels, sr_ratio, stride=sr_ratio)
            self.layer_norm = nn.LayerNorm(channels, eps=LN_EPS)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return x.reshape(b, n, self.num_heads, c // self.num_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        b, n, c = x.shape
        kv = x
        if self.sr_ratio > 1:
            kv = self.layer_norm(_map_to_tokens(_conv_on_tokens(self.sr, _tokens_to_map(x, h, w))))
        q, k, v = self._heads(self.query(x)), self._heads(self.key(kv)), self._heads(self.value(kv))
        # Scores Q K^T / sqrt(C / heads), softmax over keys (SDPA's default scale is exactly that).
        out = F.scaled_dot_product_attention(q, k, v)
        return out.transpose(1, 2).reshape(b, n, c)


class AttentionOutput(nn.Module):
    """The output projection of the attention (named ``attention.output.dense`` in the checkpoints)."""

    def __init__(self, channels: int):
        super().__init__()
        self.dense = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dense(x)


class MiTAttention(nn.Module):
    """Efficient self-attention (``self``) followed by its output projection (``output``)."""

    def __init__(self, channels: int, num_heads: int, sr_ratio: int):
        super().__init__()
        self.self = EfficientSelfAttention(channels, num_heads, sr_ratio)
        self.output = AttentionOutput(channels)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        return self.output(self.self(x, h, w))


class DepthwiseConv(nn.Module):
    """Depthwise 3x3 Conv2d applied to tokens on their (h, w) grid."""

    def __init__(self, channels: int):
        super().__init__()
        self.dwconv = nn.Conv2d(channels, channels, 3, padding=1, groups=channels)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        return _map_to_tokens(_conv_on_tokens(self.dwconv, _tokens_to_map(x, h, w)))


class MixFFN(nn.Module):
    """Linear(C, rC) -> depthwise 3x3 conv -> GELU (erf) -> Linear(rC, C)."""

    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.dense1 = nn.Linear(channels, hidden)
        self.dwconv = DepthwiseConv(hidden)
        self.dense2 = nn.Linear(hidden, channels)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        return self.dense2(F.gelu(self.dwconv(self.dense1(x), h, w)))


class MiTBlock(nn.Module):
    """x + Attn(LN1(x)), then x + MixFFN(LN2(x)); drop-path on both branches while training."""

    def __init__(self, channels: int, num_heads: int, sr_ratio: int, mlp_ratio: int, drop_path: float = 0.0):
        super().__init__()
        self.layer_norm_1 = nn.LayerNorm(channels, eps=LN_EPS)
        self.attention = MiTAttention(channels, num_heads, sr_ratio)
        self.drop_path = DropPath(drop_path)
        self.layer_norm_2 = nn.LayerNorm(channels, eps=LN_EPS)
        self.mlp = MixFFN(channels, channels * mlp_ratio)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        x = x + self.drop_path(self.attention(self.layer_norm_1(x), h, w))
        return x + self.drop_path(self.mlp(self.layer_norm_2(x), h, w))


class MiTStages(nn.Module):
    """The four stages' modules, grouped by kind as in transformers' ``SegformerEncoder``."""

    def __init__(self, config: MiTConfig, drop_path_rate: float = 0.0):
        super().__init__()
        c_in = (config.in_channels,) + tuple(config.hidden_sizes[:-1])
        self.patch_embeddings = nn.ModuleList(
            OverlapPatchEmbed(c_in[s], config.hidden_sizes[s], config.patch_sizes[s], config.strides[s])
            for s in range(4))
        # Drop-path probability grows linearly over all blocks, 0 for the first.
        total = sum(config.depths)
        rates = [drop_path_rate * i / max(total - 1, 1) for i in range(total)]
        self.block = nn.ModuleList()
        for s in range(4):
            first = sum(config.depths[:s])
            self.block.append(nn.ModuleList(
                MiTBlock(config.hidden_sizes[s], config.num_heads[s], config.sr_ratios[s], config.mlp_ratio,
                         rates[first + j]) for j in range(config.depths[s])))
        self.layer_norm = nn.ModuleList(nn.LayerNorm(c, eps=LN_EPS) for c in config.hidden_sizes)


class MixTransformer(nn.Module):
    """MiT encoder: ``forward(x) -> [F0, F1, F2, F3]``, Fs of shape (B, C_s, h_s, w_s) at strides
    4, 8, 16, 32 (each side ``ceil``-like: 402 -> 101, 51, 26, 13).

    ``stage_hook(s, Fs) -> Fs'``, when given, replaces stage s's output, both in the returned list and
    as the input of stage s + 1. Its state_dict keys equal transformers 4.x ``SegformerModel``'s.
    """

    def __init__(self, variant: str | MiTConfig = "b0", drop_path_rate: float = 0.0):
        super().__init__()
        self.config = mit_config(variant)
        self.encoder = MiTStages(self.config, drop_path_rate)
        self.apply(init_mit_weights)

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return self.config.hidden_sizes

    def forward(self, x: torch.Tensor, stage_hook=None) -> list[torch.Tensor]:
        stages = self.encoder
        features = []
        for s in range(4):
            tokens, h, w = stages.patch_embeddings[s](x)
            for block in stages.block[s]:
                tokens = block(tokens, h, w)
            x = _tokens_to_map(stages.layer_norm[s](tokens), h, w).contiguous()
            if stage_hook is not None:
                x = stage_hook(s, x)
            features.append(x)
        return features


def init_mit_weights(module: nn.Module) -> None:
    """Initialisation for training from scratch (SegFormer's recipe): Linear truncated normal
    std 0.02, Conv2d normal with std sqrt(2 / fan_out), LayerNorm 1 / 0, biases 0."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv2d):
        fan_out = module.kernel_size[0] * module.kernel_size[1] * module.out_channels // module.groups
        nn.init.normal_(module.weight, 0.0, (2.0 / fan_out) ** 0.5)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
