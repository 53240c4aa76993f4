"""The conditional 1D U-Net that predicts the flow's vector field v(xi_tau, tau, C) (paper III-C.2).

The sequence axis is the n+1 = 11 control points, the channels are (x, y). Every residual block is
conditioned by FiLM on [sinusoidal embedding of tau, pooled context] and, optionally, cross-attends to
the context tokens. With L levels the sequence is right-padded (edge value) to a multiple of 2^(L-1)
(11 -> 12 for two or three levels) and the output cropped back, so the network always returns exactly
the input's shape (a diffusion-policy U-Net with two down levels silently returns 12 points for 11).
The network only predicts; the loss and the sampler live in `crowdfm.models.flow`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from crowdfm.errors import ConfigError


@dataclass
class UNetConfig:
    """Widths and depths of the vector-field U-Net."""

    channels: tuple[int, ...] = (32, 64)
    """channels per resolution level (one entry = a single resolution, no down-sampling)"""
    blocks: int = 1
    """residual blocks per stage (each down level, the middle, each up level)"""
    time_dim: int = 32
    """width of the sinusoidal flow-time embedding"""
    kernel_size: int = 3
    """temporal kernel of the convolutions (odd)"""
    groups: int = 8
    """GroupNorm groups (must divide every entry of channels)"""
    cross_attention: bool = False
    """also cross-attend from the control points to the context tokens in every residual block"""
    attention_heads: int = 4
    """heads of that cross-attention (must divide every entry of channels)"""

    def __post_init__(self):
        self.channels = tuple(self.channels)
        if not self.channels or not all(isinstance(c, int) and c >= 1 for c in self.channels):
            raise ConfigError(f"UNetConfig.channels must be a non-empty list of positive integers, got {self.channels!r}")
        for name in ("blocks", "time_dim", "groups", "attention_heads"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"UNetConfig.{name} must be an integer >= 1, got {value!r}")
        if self.time_dim % 2:
            raise ConfigError(f"UNetConfig.time_dim must be even, got {self.time_dim}")
        if not (isinstance(self.kernel_size, int) and self.kernel_size >= 1 and self.kernel_size % 2 == 1):
            raise ConfigError(f"UNetConfig.kernel_size must be a positive odd integer, got {self.kernel_size!r}")
        divisors = ["groups"] + (["attention_heads"] if self.cross_attention else [])
        for name in divisors:
            bad = [c for c in self.channels if c % getattr(self, name)]
            if bad:
                raise ConfigError(f"UNetConfig.{name}={getattr(self, name)} must divide every channel count, not {bad}")


class SinusoidalPosEmb(nn.Module):
    """tau (B,) in [0, 1] -> (B, dim): sin/cos of scale * tau at geometric frequencies 1 .. 1/10000."""

    def __init__(self, dim: int, scale: float = 1000.0):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1)), persistent=False)
        self.scale = scale

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        angles = self.scale * tau[:, None] * self.freqs  # (B, dim/2)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> SiLU, length preserving: (B, in, L) -> (B, out, L)."""

    def __init__(self, cin: int, cout: int, kernel_size: int, groups: int):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, kernel_size, padding=kernel_size // 2), nn.GroupNorm(groups, cout), nn.SiLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class CrossAttention(nn.Module):
    """x (B, C, L) attends to tokens (B, T, D); returns x plus the attended values."""

    def __init__(self, channels: int, token_dim: int, heads: int):
        super().__init__()
        self.norm = nn.GroupNorm(1, channels)
        self.attention = nn.MultiheadAttention(channels, heads, kdim=token_dim, vdim=token_dim, batch_first=True)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        query = self.norm(x).transpose(1, 2)  # (B, L, C)
        attended, _ = self.attention(query, tokens, tokens, need_weights=False)
        return x + attended.transpose(1, 2)


class ResidualBlock(nn.Module):
    """Two Conv1dBlocks with FiLM (per-channel scale and shift from `cond`) between them:
    x (B * K, in, L), cond (B, cond_dim) [, tokens (B * K, T, D)] -> (B * K, out, L).

    The K rows b*K .. b*K+K-1 of x share row b of cond (K draws of one context): the FiLM projection is
    computed once per context row and broadcast, so its cost does not grow with K."""

    def __init__(self, cin: int, cout: int, cond_dim: int, config: UNetConfig, token_dim: int):
        super().__init__()
        self.block1 = Conv1dBlock(cin, cout, config.kernel_size, config.groups)
        self.block2 = Conv1dBlock(cout, cout, config.kernel_size, config.groups)
        self.film = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 2 * cout))
        self.cross = CrossAttention(cout, token_dim, config.attention_heads) if config.cross_attention else None
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor, tokens: torch.Tensor | None) -> torch.Tensor:
        scale, shift = self.film(cond)[:, None, :, None].chunk(2, dim=2)  # each (B, 1, out, 1)
        h = self.block1(x)  # (B * K, out, L)
        h = (h.unflatten(0, (cond.shape[0], -1)) * (1 + scale) + shift).flatten(0, 1)
        h = self.block2(h)
        if self.cross is not None:
            h = self.cross(h, tokens)
        return h + self.skip(x)


class ConditionalUNet1D(nn.Module):
    """v = net(xi (B * K, 2, L), tau (B,) or scalar, pooled (B, D), tokens (B, T, D)) -> (B * K, 2, L).

    K >= 1 draws per context row, grouped: rows b*K .. b*K+K-1 of xi belong to context row b."""

    def __init__(self, config: UNetConfig, context_dim: int, in_channels: int = 2):
        super().__init__()
        self.config = config
        chans = config.channels
        cond_dim = config.time_dim + context_dim
        self.time_embedding = nn.Sequential(
            SinusoidalPosEmb(config.time_dim), nn.Linear(config.time_dim, 4 * config.time_dim), nn.SiLU(),
            nn.Linear(4 * config.time_dim, config.time_dim),
        )

        def res(cin: int, cout: int) -> ResidualBlock:
            return ResidualBlock(cin, cout, cond_dim, config, context_dim)

        def stage(cin: int, cout: int) -> nn.ModuleList:
            return nn.ModuleList([res(cin if b == 0 else cout, cout) for b in range(config.blocks)])

        self.down = nn.ModuleList([stage(chans[i - 1] if i else in_channels, c) for i, c in enumerate(chans)])
        self.downsample = nn.ModuleList([nn.Conv1d(c, c, 3, stride=2, padding=1) for c in chans[:-1]])
        self.mid = stage(chans[-1], chans[-1])
        # up level i takes the level below it (or the middle) concatenated with level i's skip
        self.up = nn.ModuleList([stage(chans[min(i + 1, len(chans) - 1)] + c, c) for i, c in enumerate(chans)])
        self.upsample = nn.ModuleList([nn.ConvTranspose1d(c, c, 4, stride=2, padding=1) for c in chans[1:]])
        self.final = nn.Sequential(Conv1dBlock(chans[0], chans[0], config.kernel_size, config.groups), nn.Conv1d(chans[0], in_channels, 1))

    def forward(self, xi: torch.Tensor, tau: torch.Tensor | float, pooled: torch.Tensor, tokens: torch.Tensor | None = None) -> torch.Tensor:
        length = xi.shape[-1]
        multiple = 2 ** (len(self.config.channels) - 1)
        x = F.pad(xi, (0, -length % multiple), mode="replicate") if length % multiple else xi  # (B, 2, L')
        if xi.shape[0] % pooled.shape[0]:
            raise ConfigError(f"xi batch {xi.shape[0]} is not a multiple of the context batch {pooled.shape[0]}")
        draws = xi.shape[0] // pooled.shape[0]
        if not isinstance(tau, torch.Tensor):  # (a tensor tau stays an input of a traced copy, not a constant)
            tau = torch.tensor(tau, device=xi.device)
        tau = tau.to(xi.dtype).expand(pooled.shape[0])  # (B,)
        cond = torch.cat([self.time_embedding(tau), pooled], dim=-1)  # (B, time_dim + D)
        if tokens is not None:
            tokens = tokens.repeat_interleave(draws, dim=0)  # (B * K, T, D)
        skips = []
        for i, blocks in enumerate(self.down):
            x = self._run(blocks, x, cond, tokens)
            skips.append(x)
            if i < len(self.downsample):
                x = self.downsample[i](x)
        x = self._run(self.mid, x, cond, tokens)
        for i in reversed(range(len(self.up))):
            x = self._run(self.up[i], torch.cat([x, skips[i]], dim=1), cond, tokens)
            if i > 0:
                x = self.upsample[i - 1](x)
        return self.final(x)[..., :length]

    @staticmethod
    def _run(blocks: nn.ModuleList, x: torch.Tensor, cond: torch.Tensor, tokens: torch.Tensor | None) -> torch.Tensor:
        for block in blocks:
            x = block(x, cond, tokens)
        return x
