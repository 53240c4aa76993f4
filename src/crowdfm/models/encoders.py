"""The multi-modal conditioning encoder of the paper's section III-C.1: observation -> context tokens C.

    static  : points (B, N, 2) -> per-point 1x1 convs + ReLU -> masked max-pool -> MLP -> (B, D)
    dynamic : peds (B, M, 4)   -> per-track MLP + slot embedding -> Transformer (4 heads) -> masked max-pool
                                  -> MLP -> (B, D)
    goal    : heading (B, 2)   -> MLP -> (B, D)
    ego     : [velocity, acceleration] (B, 4) -> MLP -> (B, D)     (optional: `use_velocity_token`)
    fusion  : the T tokens -> Transformer (8 heads, 3 layers) -> tokens (B, T, D), pooled = mean (B, D)

An empty set (no points, no pedestrians) pools to a learned "empty" vector, never to -inf or NaN. A
zero-size set (N = 0 or M = 0 slots) is the same as a fully masked one: it gives exactly the same output.
The inputs are expected normalised (`crowdfm.models.normalizer`); `FlowModel.encode` does that.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from crowdfm.errors import ConfigError


@dataclass
class EncoderConfig:
    """Widths and depths of the context encoder."""

    d_model: int = 64
    """width D of every context token"""
    point_hidden: int = 64
    """channels of the per-point 1x1 convolutions"""
    point_layers: int = 2
    """number of per-point 1x1 convolutions"""
    ped_layers: int = 1
    """Transformer layers over the pedestrians"""
    ped_heads: int = 4
    """attention heads over the pedestrians"""
    max_peds: int = 10
    """number of pedestrian slots M (size of the slot embedding)"""
    fusion_layers: int = 3
    """Transformer layers of the fusion encoder"""
    fusion_heads: int = 8
    """attention heads of the fusion encoder"""
    ff_mult: int = 2
    """Transformer feed-forward width as a multiple of d_model"""
    dropout: float = 0.0
    """dropout inside the Transformers"""
    use_velocity_token: bool = True
    """add the ego state (velocity, acceleration) as a fourth token"""

    def __post_init__(self):
        for name in ("d_model", "point_hidden", "point_layers", "ped_layers", "ped_heads", "max_peds",
                     "fusion_layers", "fusion_heads", "ff_mult"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"EncoderConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("ped_heads", "fusion_heads"):
            if self.d_model % getattr(self, name):
                raise ConfigError(f"EncoderConfig.d_model={self.d_model} must be divisible by {name}={getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"EncoderConfig.dropout must be in [0, 1), got {self.dropout!r}")

    @property
    def num_tokens(self) -> int:
        return 4 if self.use_velocity_token else 3


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def masked_max(features: torch.Tensor, mask: torch.Tensor, empty: torch.Tensor) -> torch.Tensor:
    """Max over the real entries: features (B, n, C), mask (B, n) -> (B, C); rows with no real entry get `empty` (C,).
    n = 0 (no slots at all) gives `empty` for every row."""
    if features.shape[1] == 0:
        return empty.to(features.dtype).expand(features.shape[0], empty.shape[-1])
    pooled = features.masked_fill(~mask[..., None], float("-inf")).amax(dim=1)  # (B, C)
    return torch.where(mask.any(dim=1, keepdim=True), pooled, empty)


def pad_empty_set(values: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A set with zero slots, values (B, 0, w) and mask (B, 0), as one padded slot (zeros, mask False), so that it
    runs through exactly the code of a fully masked set; any other set is returned unchanged."""
    if values.shape[1] > 0:
        return values, mask
    return values.new_zeros((values.shape[0], 1, values.shape[2])), mask.new_zeros((mask.shape[0], 1))


def transformer(d_model: int, heads: int, layers: int, ff_mult: int, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d_model, heads, ff_mult * d_model, dropout, batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class PointCloudEncoder(nn.Module):
    """points (B, N, 2), points_mask (B, N) -> C_static (B, D)."""

    def __init__(self, config: EncoderConfig):
        super().__init__()
        convs: list[nn.Module] = []
        width = 2
        for _ in range(config.point_layers):
            convs += [nn.Conv1d(width, config.point_hidden, kernel_size=1), nn.ReLU()]
            width = config.point_hidden
        self.point_features = nn.Sequential(*convs)
        self.empty = nn.Parameter(torch.zeros(config.point_hidden))
        self.head = mlp([config.point_hidden, config.d_model, config.d_model])

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        points, mask = pad_empty_set(points, mask)  # N = 0: the same as N fully masked slots
        features = self.point_features(points.transpose(1, 2)).transpose(1, 2)  # (B, N, H)
        return self.head(masked_max(features, mask, self.empty))


class DynamicObstacleEncoder(nn.Module):
    """peds (B, M, 4), peds_mask (B, M) -> C_dynamic (B, D)."""

    def __init__(self, config: EncoderConfig):
        super().__init__()
        d = config.d_model
        self.max_peds = config.max_peds
        self.embed = mlp([4, d, d])
        self.slot = nn.Embedding(config.max_peds, d)
        self.attention = transformer(d, config.ped_heads, config.ped_layers, config.ff_mult, config.dropout)
        self.empty = nn.Parameter(torch.zeros(d))
        self.head = mlp([d, d, d])

    def forward(self, peds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        num = peds.shape[1]
        if num > self.max_peds:
            raise ConfigError(f"peds has {num} slots but the encoder was built for max_peds={self.max_peds}")
        peds, mask = pad_empty_set(peds, mask)  # M = 0: the same as M fully masked slots
        tokens = self.embed(peds) + self.slot.weight[: peds.shape[1]]  # (B, M, D)
        # A row with no pedestrian would attend to nothing (NaN): let it attend to slot 0; its pooled
        # value is replaced by `empty` anyway.
        attend = mask.clone()
        attend[:, 0] |= ~mask.any(dim=1)
        tokens = self.attention(tokens, src_key_padding_mask=~attend)  # (B, M, D)
        return self.head(masked_max(tokens, mask, self.empty))


class ContextEncoder(nn.Module):
    """Normalised input batch -> (tokens (B, T, D), pooled (B, D)), T = 3 or 4 (see module docstring)."""

    def __init__(self, config: EncoderConfig):
        super().__init__()
        d = config.d_model
        self.config = config
        self.static = PointCloudEncoder(config)
        self.dynamic = DynamicObstacleEncoder(config)
        self.goal = mlp([2, d, d])
        self.ego = mlp([4, d, d]) if config.use_velocity_token else None
        self.fusion = transformer(d, config.fusion_heads, config.fusion_layers, config.ff_mult, config.dropout)
        self.out_norm = nn.LayerNorm(d)

    def forward(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = [
            self.static(inputs["points"], inputs["points_mask"]),
            self.dynamic(inputs["peds"], inputs["peds_mask"]),
            self.goal(inputs["heading"]),
        ]
        if self.ego is not None:
            tokens.append(self.ego(torch.cat([inputs["velocity"], inputs["acceleration"]], dim=-1)))
        fused = self.out_norm(self.fusion(torch.stack(tokens, dim=1)))  # (B, T, D)
        return fused, fused.mean(dim=1)
