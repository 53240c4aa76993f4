"""CrowdSurfer's observation embedding: occupancy map, pedestrian history and heading -> one vector (the prior's
condition).

    static   occupancy (B, 1, 60, 60) -> 4 strided 3x3 Conv2d + BatchNorm + ReLU (60 -> 30 -> 15 -> 8 -> 4)
             -> flatten -> MLP -> (B, D)
    dynamic  peds (B, T, M, 4) -> per-track MLP -> masked mean over the tracks of each report -> Linear
             -> (B, T, D), with a flag "the report holds a track" -> LSTM over the T reports -> last output
             -> Linear -> (B, D)
    goal     heading (B, 2) unit vector -> Linear + ReLU -> (B, D // 8)
    combine  concat -> Linear + ReLU -> (B, D)

The layout is the public code's (CNN on the map, per-obstacle 1x1 layers pooled per time step, an LSTM over the
time steps, a small heading branch, one combining layer). Sized for a CPU: its map CNN runs 1 -> 256 channels at
full 60 x 60 resolution (1.4 GMAC per map, too slow to train here); ours strides by 2 at every layer (3 MMAC) and
keeps the spatial layout (flatten) where the public one averages it away. Its pooling over obstacles averages the
padded slots too (padded with 0 or 1000 in different places); ours averages the real tracks only. It takes the
heading as one angle (a jump at +-pi); ours the unit vector.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from crowdfm.errors import ConfigError


@dataclass(frozen=True)
class EmbeddingConfig:
    dim: int = 32
    """D, the observation embedding (the prior's condition)"""
    map_channels: tuple[int, ...] = (16, 32, 64, 64)
    """channels of the strided map convolutions"""
    map_hidden: int = 128
    """hidden width of the map MLP"""
    ped_hidden: int = 64
    """hidden width of the per-track MLP"""
    lstm_hidden: int = 32
    """LSTM width over the reports"""
    position_scale: float = 5.0
    """track positions are divided by this (m) before the network"""

    def __post_init__(self):
        if not (isinstance(self.map_channels, (tuple, list)) and len(self.map_channels) >= 1):
            raise ConfigError(f"EmbeddingConfig.map_channels must be a non-empty tuple of integers, got {self.map_channels!r}")
        object.__setattr__(self, "map_channels", tuple(self.map_channels))
        for name, v in [("dim", self.dim), ("map_hidden", self.map_hidden), ("ped_hidden", self.ped_hidden),
                        ("lstm_hidden", self.lstm_hidden)] + [("map_channels", c) for c in self.map_channels]:
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"EmbeddingConfig.{name} must hold integers >= 1, got {v!r}")
        if self.dim < 8:
            raise ConfigError(f"EmbeddingConfig.dim must be >= 8 (the heading branch has dim // 8), got {self.dim}")
        if not (isinstance(self.position_scale, (int, float)) and 0 < self.position_scale < float("inf")):
            raise ConfigError(f"EmbeddingConfig.position_scale must be a positive number, got {self.position_scale!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["map_channels"] = list(self.map_channels)
        return d


def _map_size(size: int, layers: int) -> int:
    for _ in range(layers):
        size = (size + 1) // 2  # 3x3, stride 2, padding 1
    return size


class ObservationEmbedding(nn.Module):
    def __init__(self, config: EmbeddingConfig = EmbeddingConfig(), map_size: int = 60):
        super().__init__()
        self.config = cfg = config
        convs, width = [], 1
        for c in cfg.map_channels:
            convs += [nn.Conv2d(width, c, 3, stride=2, padding=1), nn.BatchNorm2d(c), nn.ReLU()]
            width = c
        side = _map_size(map_size, len(cfg.map_channels))
        self.static = nn.Sequential(*convs, nn.Flatten(), nn.Linear(width * side * side, cfg.map_hidden), nn.ReLU(),
                                    nn.Linear(cfg.map_hidden, cfg.dim))
        self.track = nn.Sequential(nn.Linear(4, cfg.ped_hidden // 2), nn.ReLU(), nn.Linear(cfg.ped_hidden // 2, cfg.ped_hidden),
                                   nn.ReLU())
        self.report = nn.Linear(cfg.ped_hidden, cfg.dim)
        self.lstm = nn.LSTM(cfg.dim + 1, cfg.lstm_hidden, batch_first=True)
        self.dynamic = nn.Linear(cfg.lstm_hidden, cfg.dim)
        self.goal = nn.Sequential(nn.Linear(2, cfg.dim // 8), nn.ReLU())
        self.combine = nn.Sequential(nn.Linear(2 * cfg.dim + cfg.dim // 8, cfg.dim), nn.ReLU())
        scale = cfg.position_scale
        self.register_buffer("track_scale", torch.tensor([scale, scale, 1.0, 1.0]), persistent=False)

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """inputs of `crowdfm.models.crowdsurfer.inputs.network_inputs` -> (B, D)."""
        static = self.static(inputs["occupancy"])  # (B, D)
        mask = inputs["peds_mask"].float()  # (B, T, M)
        tracks = self.track(inputs["peds"] / self.track_scale)  # (B, T, M, H)
        count = mask.sum(-1, keepdim=True)  # (B, T, 1)
        pooled = (tracks * mask[..., None]).sum(-2) / count.clamp_min(1.0)  # (B, T, H): mean of the real tracks
        reports = torch.cat([self.report(pooled), (count > 0).float()], dim=-1)  # (B, T, D + 1)
        dynamic = self.dynamic(self.lstm(reports)[0][:, -1])  # (B, D)
        return self.combine(torch.cat([static, dynamic, self.goal(inputs["heading"])], dim=-1))
