"""DRL-VO's networks (pure torch; stable-baselines3 only wraps them for training, `crowdfm.train.drl_vo`).

Input: the flat (B, 19202) observation of `crowdfm.planning.drl_vo_inputs`: pedestrian map (2 x 80 x 80), LiDAR
map (80 x 80), subgoal (2). The LiDAR map and the two pedestrian channels are stacked to (B, 3, 80, 80) (scan
first, as DRL-VO does) and go through a CNN; its pooled output and the subgoal go through Linear -> 256 + ReLU.

- `FullCNN` ("full"): DRL-VO's `custom_cnn_full.py`, the faithful configuration (~4 GFLOP a forward pass): stem
  conv 3x3 64 + BN + ReLU + maxpool 3x3 stride 1; ResNet bottleneck blocks of expansion 2, layers [2, 1, 1]
  (128, 256 stride 2, 512 stride 2 channels); after layer 2 a 1x1-3x3-1x1 block (256 -> 128 -> 128 -> 256) plus a
  1x1 stride-2 skip from layer 1's output; after layer 3 a block 512 -> 256 -> 256 -> 512 plus a 1x1 stride-4 skip
  from the stem; average pool to 512; Linear 514 -> 256 + ReLU. Kaiming init, zero-init of each bottleneck's last BN.
- `SmallCNN` ("small"): the CPU-trainable configuration with the same inputs (~4 MFLOP): conv 4x4 stride 4 32 +
  ReLU, conv 3x3 stride 2 64 + ReLU, conv 3x3 stride 2 64 + ReLU -> 64 x 5 x 5; Linear 1602 -> 256 + ReLU.

`DrlVoActor` is the policy part of stable-baselines3's ActorCriticPolicy with DRL-VO's heads (policy MLP [256],
Tanh; a state-independent log-std), under SB3's parameter names, so that an SB3 policy's tensors load into it:
`features_extractor.*`, `mlp_extractor.policy_net.*`, `action_net.*`, `log_std`. Checkpoints: a folder with
`model.safetensors` and `config.json` (`save_actor` / `load_actor`, the helpers of `crowdfm.models.checkpoint`).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.checkpoint import (
    CONFIG_FILE,
    HASH_KEY,
    build_config,
    load_weights,
    read_checkpoint_json,
    save_weights,
)

OBS_SIZE = 19202
PED_SIZE = 12800
SCAN_SIZE = 6400
EXTRACTORS = ("small", "full")
FORMAT = "crowdfm.drl_vo/1"
"""identifies the checkpoint kind and layout version inside config.json"""


@dataclass(frozen=True)
class DrlVoNetConfig:
    extractor: str = "small"
    """the CNN: "small" (CPU-trainable) or "full" (DRL-VO's custom_cnn_full)"""
    features_dim: int = 256
    """the extractor's output size (DRL-VO: 256)"""
    pi: tuple[int, ...] = (256,)
    """hidden sizes of the policy MLP (DRL-VO: [256])"""
    vf: tuple[int, ...] = (128,)
    """hidden sizes of the value MLP (DRL-VO: [128]; training only, not exported)"""

    def __post_init__(self):
        if self.extractor not in EXTRACTORS:
            raise ConfigError(f"DrlVoNetConfig.extractor must be one of {', '.join(EXTRACTORS)}, got {self.extractor!r}")
        object.__setattr__(self, "pi", tuple(self.pi))
        object.__setattr__(self, "vf", tuple(self.vf))
        for name in ("pi", "vf"):
            sizes = getattr(self, name)
            if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in sizes):
                raise ConfigError(f"DrlVoNetConfig.{name} must be positive integers, got {sizes!r}")
        if not (isinstance(self.features_dim, int) and self.features_dim >= 1):
            raise ConfigError(f"DrlVoNetConfig.features_dim must be a positive integer, got {self.features_dim!r}")


def split_observation(obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 19202) -> (grid (B, 3, 80, 80): scan, ped vx, ped vy; subgoal (B, 2))."""
    if obs.ndim != 2 or obs.shape[1] != OBS_SIZE:
        raise ConfigError(f"a DRL-VO observation batch must have shape (B, {OBS_SIZE}), got {tuple(obs.shape)}")
    ped = obs[:, :PED_SIZE].reshape(-1, 2, 80, 80)
    scan = obs[:, PED_SIZE:PED_SIZE + SCAN_SIZE].reshape(-1, 1, 80, 80)
    return torch.cat([scan, ped], dim=1), obs[:, PED_SIZE + SCAN_SIZE:]


def _conv_bn(cin: int, cout: int, kernel: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False), nn.BatchNorm2d(cout)]


class Bottleneck(nn.Module):
    """ResNet bottleneck of expansion 2: 1x1 (width) -> 3x3 (width, stride) -> 1x1 (2 width), plus the identity
    or a 1x1 projection when the shape changes; ReLU after the sum."""

    expansion = 2

    def __init__(self, cin: int, width: int, stride: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(*_conv_bn(cin, width, 1), nn.ReLU(inplace=True), *_conv_bn(width, width, 3, stride),
                                  nn.ReLU(inplace=True), *_conv_bn(width, cout, 1))
        self.project = nn.Sequential(*_conv_bn(cin, cout, 1, stride)) if stride != 1 or cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.project is None else self.project(x)
        return torch.relu(self.body(x) + identity)


def _side_block(cin: int, mid: int) -> nn.Sequential:
    """1x1 cin -> mid, 3x3 mid -> mid, 1x1 mid -> cin, each with BN (ReLU between), biased convolutions."""
    return nn.Sequential(
        nn.Conv2d(cin, mid, 1), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
        nn.Conv2d(mid, mid, 3, padding=1), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
        nn.Conv2d(mid, cin, 1), nn.BatchNorm2d(cin))


class FullCNN(nn.Module):
    """DRL-VO's custom_cnn_full: (B, 19202) -> (B, features_dim). Shapes in the comments for B = 1."""

    def __init__(self, features_dim: int = 256):
        super().__init__()
        self.stem = nn.Sequential(*_conv_bn(3, 64, 3), nn.ReLU(inplace=True), nn.MaxPool2d(3, stride=1, padding=1))
        self.layer1 = nn.Sequential(Bottleneck(64, 64), Bottleneck(128, 64))  # (128, 80, 80)
        self.layer2 = Bottleneck(128, 128, stride=2)  # (256, 40, 40)
        self.block2 = _side_block(256, 128)
        self.skip2 = nn.Sequential(nn.Conv2d(128, 256, 1, stride=2), nn.BatchNorm2d(256))
        self.layer3 = Bottleneck(256, 256, stride=2)  # (512, 20, 20)
        self.block3 = _side_block(512, 256)
        self.skip3 = nn.Sequential(nn.Conv2d(64, 512, 1, stride=4), nn.BatchNorm2d(512))
        self.head = nn.Sequential(nn.Linear(512 + 2, features_dim), nn.ReLU())
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.xavier_normal_(m.weight)
        for m in self.modules():
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.body[-1].weight)  # zero-init residual: each block starts as its shortcut

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        grid, goal = split_observation(obs)  # (B, 3, 80, 80), (B, 2)
        stem = self.stem(grid)  # (B, 64, 80, 80)
        x1 = self.layer1(stem)  # (B, 128, 80, 80)
        x = self.layer2(x1)  # (B, 256, 40, 40)
        x = torch.relu(self.block2(x) + self.skip2(x1))
        x = self.layer3(x)  # (B, 512, 20, 20)
        x = torch.relu(self.block3(x) + self.skip3(stem))
        pooled = x.mean(dim=(2, 3))  # (B, 512)
        return self.head(torch.cat([pooled, goal], dim=1))


class SmallCNN(nn.Module):
    """The CPU-trainable extractor: (B, 19202) -> (B, features_dim)."""

    def __init__(self, features_dim: int = 256):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, 32, 4, stride=4), nn.ReLU(),  # (B, 32, 20, 20)
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),  # (B, 64, 10, 10)
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.ReLU(),  # (B, 64, 5, 5)
            nn.Flatten())
        self.head = nn.Sequential(nn.Linear(64 * 5 * 5 + 2, features_dim), nn.ReLU())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        grid, goal = split_observation(obs)
        return self.head(torch.cat([self.conv(grid), goal], dim=1))


def make_extractor(config: DrlVoNetConfig) -> nn.Module:
    return (FullCNN if config.extractor == "full" else SmallCNN)(config.features_dim)


def mlp(sizes: tuple[int, ...], cin: int) -> nn.Sequential:
    """SB3's MlpExtractor branch: Linear + Tanh per hidden size."""
    layers: list[nn.Module] = []
    for n in sizes:
        layers += [nn.Linear(cin, n), nn.Tanh()]
        cin = n
    return nn.Sequential(*layers)


class _PolicyBranch(nn.Module):
    """Holds `policy_net` so that the parameter names read `mlp_extractor.policy_net.*`, as in SB3."""

    def __init__(self, config: DrlVoNetConfig):
        super().__init__()
        self.policy_net = mlp(config.pi, config.features_dim)


class DrlVoActor(nn.Module):
    """obs (B, 19202) -> (mean (B, 2), std (B, 2)) of the Gaussian over the action in [-1, 1]^2 (before clipping)."""

    def __init__(self, config: DrlVoNetConfig = DrlVoNetConfig()):
        super().__init__()
        self.config = config
        self.features_extractor = make_extractor(config)
        self.mlp_extractor = _PolicyBranch(config)
        self.action_net = nn.Linear(config.pi[-1] if config.pi else config.features_dim, 2)
        self.log_std = nn.Parameter(torch.zeros(2))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        latent = self.mlp_extractor.policy_net(self.features_extractor(obs))
        mean = self.action_net(latent)
        return mean, self.log_std.exp().expand_as(mean)


def save_actor(actor: DrlVoActor, directory: str | os.PathLike, meta: dict | None = None) -> Path:
    """Write `model.safetensors` and `config.json` (the net config and the JSON-able `meta`) into `directory`."""
    config = {"format": FORMAT, "config": asdict(actor.config), "meta": meta or {}}
    return save_weights(actor, directory, config, FORMAT)


def load_actor(directory: str | os.PathLike) -> DrlVoActor:
    """The actor stored in `directory` (eval mode); CheckpointError naming the file or tensor on any mismatch."""
    saved = read_checkpoint_json(directory, FORMAT, kind="DRL-VO ")
    config = build_config(saved, lambda section: DrlVoNetConfig(**section), Path(directory) / CONFIG_FILE, "DRL-VO net")
    actor = DrlVoActor(config)
    load_weights(actor, directory, kind="DRL-VO ", sha256=saved.get(HASH_KEY))
    return actor.eval()


def load_actor_meta(directory: str | os.PathLike) -> dict:
    return read_checkpoint_json(directory, FORMAT, kind="DRL-VO ").get("meta", {})
