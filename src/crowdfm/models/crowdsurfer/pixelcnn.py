"""CrowdSurfer's prior over the VQ-VAE's code sequence: a gated, masked Conv1d "PixelCNN" conditioned on the
observation embedding, trained with cross-entropy to the codes of the expert trajectory.

    prior = PixelCNNPrior(PriorConfig(), codebook_size=64, length=96, condition_dim=32)
    logits = prior(codes, condition)                 # (B, L, C): teacher forcing, position i sees codes < i only
    codes = prior.sample(condition, 50, generator)   # (B, 50, L) long: code by code

Layers: a gated masked convolution of type A (position i sees inputs < i) over the one-hot codes, then
`layers - 1` of type B (i sees <= i, i.e. the layer below at i and before), each
h <- h + BatchNorm(tanh(W_f * h + V_f c) . sigmoid(W_g * h + V_g c)), and a 1x1 convolution to the logits. Output
i therefore depends on codes < i only (`tests/models/test_crowdsurfer.py` checks it by perturbation), and the
receptive field reaches `layers * (kernel // 2)` codes back.

Two variants (`PriorConfig.autoregressive`):
- True: trained with teacher forcing (the input is the one-hot expert codes) and sampled code by code: each step
  runs every layer at one position only, with the last `kernel // 2` inputs of every layer cached, so sampling L
  codes costs about one full pass (`sample` checks this against the full pass in the tests).
- False, the public code's prior: the input is all zeros in training and sampling alike, so no code sees another
  and the L codes are independent categoricals given the observation (factorised), all drawn at once.
`positional` adds a learned per-position term to the first layer: the convolutions are translation-equivariant and
the 96 codes are 96 different encoder channels, so without it a factorised prior gives every code beyond the
first few (the padding's reach) the same distribution. The public code has none.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from crowdfm.errors import ConfigError


@dataclass(frozen=True)
class PriorConfig:
    channels: int = 32
    """hidden channels"""
    layers: int = 11
    """gated masked convolutions (the first of type A)"""
    kernel: int = 3
    """convolution kernel (odd)"""
    autoregressive: bool = True
    """True: teacher forcing and code-by-code sampling; False: the public code's factorised prior (zero input)"""
    positional: bool = True
    """a learned per-position term in the first layer"""

    def __post_init__(self):
        for name in ("channels", "layers", "kernel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"PriorConfig.{name} must be an integer >= 1, got {v!r}")
        if self.kernel % 2 == 0 or self.kernel < 3:
            raise ConfigError(f"PriorConfig.kernel must be odd and >= 3 (a masked kernel needs a past tap), got {self.kernel}")
        for name in ("autoregressive", "positional"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"PriorConfig.{name} must be True or False, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class MaskedConv1d(nn.Conv1d):
    """A 'same' Conv1d whose kernel taps at offsets >= 0 (type A) or > 0 (type B) are zero."""

    def __init__(self, mask_type: str, in_channels: int, out_channels: int, kernel: int, bias: bool = False):
        if mask_type not in ("A", "B"):
            raise ConfigError(f"mask_type must be 'A' or 'B', got {mask_type!r}")
        super().__init__(in_channels, out_channels, kernel, padding=kernel // 2, bias=bias)
        self.mask_type = mask_type
        mask = torch.ones(1, 1, kernel)
        mask[..., kernel // 2 + (mask_type == "B"):] = 0
        self.register_buffer("mask", mask, persistent=False)  # derived from the config: not in the state dict

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, L) -> (B, C_out, L)."""
        return F.conv1d(x, self.weight * self.mask, self.bias, padding=self.padding)

    def taps(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(past (C_out, C_in, r): the taps at offsets -r..-1, current (C_out, C_in) at offset 0 or None for type A)."""
        r = self.kernel_size[0] // 2
        return self.weight[..., :r], (self.weight[..., r] if self.mask_type == "B" else None)


class GatedLayer(nn.Module):
    """BatchNorm(tanh(W_f * x + V_f c) . sigmoid(W_g * x + V_g c)), the two convolutions fused in one."""

    def __init__(self, mask_type: str, in_channels: int, channels: int, kernel: int, condition_dim: int):
        super().__init__()
        self.channels = channels
        self.conv = MaskedConv1d(mask_type, in_channels, 2 * channels, kernel)
        self.condition = nn.Linear(condition_dim, 2 * channels)
        self.norm = nn.BatchNorm1d(channels)

    def gate(self, a: torch.Tensor) -> torch.Tensor:
        """a (B, 2C, ...) -> (B, C, ...)."""
        return torch.tanh(a[:, : self.channels]) * torch.sigmoid(a[:, self.channels:])

    def forward(self, x: torch.Tensor, cond: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, C_in, L), cond (B, 2C) (the projected condition), extra (2C, L) or None -> (B, C, L)."""
        a = self.conv(x) + cond[..., None]
        if extra is not None:
            a = a + extra
        return self.norm(self.gate(a))


class PixelCNNPrior(nn.Module):
    def __init__(self, config: PriorConfig, codebook_size: int, length: int, condition_dim: int):
        super().__init__()
        self.config, self.codebook_size, self.length = config, codebook_size, length
        c = config.channels
        self.layers = nn.ModuleList(
            [GatedLayer("A", codebook_size, c, config.kernel, condition_dim)]
            + [GatedLayer("B", c, c, config.kernel, condition_dim) for _ in range(config.layers - 1)])
        self.position = nn.Parameter(torch.zeros(2 * c, length)) if config.positional else None
        self.out = nn.Conv1d(c, codebook_size, 1)

    def forward(self, codes: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """codes (B, L) long (the targets, for teacher forcing; ignored by the factorised prior), condition (B, D)
        -> logits (B, L, C): logits[:, i] depends on codes[:, :i] only."""
        if self.config.autoregressive:
            x = F.one_hot(codes, self.codebook_size).transpose(1, 2).float()  # (B, C, L)
        else:
            x = condition.new_zeros(len(condition), self.codebook_size, self.length)
        h = self.layers[0](x, self.layers[0].condition(condition), self.position)
        for layer in self.layers[1:]:
            h = h + layer(h, layer.condition(condition))
        return self.out(h).transpose(1, 2)

    def nll(self, codes: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy (nats per code) of codes (B, L) given condition (B, D)."""
        return F.cross_entropy(self(codes, condition).transpose(1, 2), codes)

    @torch.no_grad()
    def sample(self, condition: torch.Tensor, num: int, generator: torch.Generator | None = None,
               return_logits: bool = False):
        """num code sequences per condition: condition (B, D) -> codes (B, num, L) long (and, with
        return_logits, the logits they were drawn from (B, num, L, C)). Runs in eval mode."""
        was_training = self.training
        self.eval()
        try:
            cond = condition.repeat_interleave(num, dim=0)  # (B * num, D)
            if self.config.autoregressive:
                codes, logits = self._sample_autoregressive(cond, generator)
            else:
                logits = self(cond.new_zeros(len(cond), self.length, dtype=torch.long), cond)  # (B * num, L, C)
                codes = torch.argmax(logits.double() + self._gumbel(len(cond), generator), dim=-1)  # all at once
        finally:
            self.train(was_training)
        codes = codes.view(len(condition), num, self.length)
        return (codes, logits.view(len(condition), num, self.length, -1)) if return_logits else codes

    def _gumbel(self, n: int, generator) -> torch.Tensor:
        """(n, L, C) float64 standard Gumbel noise: argmax(logits + noise) is a draw from softmax(logits)."""
        u = torch.rand(n, self.length, self.codebook_size, generator=generator, dtype=torch.float64)
        return -torch.log(-torch.log(u.clamp(1e-300, 1.0 - 1e-16)))

    def _sample_autoregressive(self, cond: torch.Tensor, generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Code by code: at step i every layer is evaluated at position i only, from its inputs at i-r..i-1
        (cached) and, for type B, at i; codes drawn by Gumbel-max from noise drawn up front with `generator`.
        cond (n, D) -> codes (n, L), logits (n, L, C).

        The loop runs in numpy (written here, not with torch ops): it is L x layers steps of a few operations on
        (n, 64) arrays, where torch's per-operation overhead (~10 us) is several times numpy's and the whole
        planning cycle would wait on it. tanh(a) = 2 sigmoid(2 a) - 1 lets one sigmoid serve both gate halves."""
        n, r, c, length = len(cond), self.config.kernel // 2, self.config.channels, self.length
        gumbel = self._gumbel(n, generator).numpy()
        double = np.r_[np.full(c, 2.0), np.ones(c)].astype(np.float32)  # (2C,): the tanh half's pre-activation x 2
        conds, weights, scales, shifts = [], [], [], []
        for layer in self.layers:
            conds.append(layer.condition(cond).numpy() * double)  # (n, 2C)
            w = (layer.conv.weight * layer.conv.mask).numpy() * double[:, None, None]  # (2C, C_in, k)
            taps = r + (layer.conv.mask_type == "B")  # offsets -r..-1 (A) or -r..0 (B)
            weights.append(np.concatenate([w[:, :, j].T for j in range(taps)], axis=0))  # (C_in * taps, 2C)
            norm = layer.norm
            scale = (norm.weight / torch.sqrt(norm.running_var + norm.eps)).numpy()  # eval-mode BatchNorm
            scales.append(scale)
            shifts.append(norm.bias.numpy() - norm.running_mean.numpy() * scale)
        position = self.position.numpy() * double[:, None] if self.position is not None else None  # (2C, L)
        w_out, b_out = self.out.weight[..., 0].numpy().T, self.out.bias.numpy()  # (c, C), (C,)
        first = weights[0].reshape(r, self.codebook_size, 2 * c)  # (r, C, 2C): tap j sees code i - r + j
        codes = np.zeros((n, length + r), np.int64)  # r leading slots stand for the zero padding
        logits = np.zeros((n, length, self.codebook_size), np.float32)
        past = [[np.zeros((n, c), np.float32) for _ in range(r)] for _ in self.layers]  # layer inputs at i-r..i-1
        rows = np.arange(n)
        for i in range(length):
            a = conds[0] + (position[:, i] if position is not None else 0.0)
            for j in range(r):
                if i - r + j >= 0:
                    a = a + first[j][codes[rows, i + j]]
            s = 1.0 / (1.0 + np.exp(-a))
            h = (2.0 * s[:, :c] - 1.0) * s[:, c:] * scales[0] + shifts[0]
            for k in range(1, len(self.layers)):
                a = conds[k] + np.concatenate(past[k] + [h], axis=1) @ weights[k]
                past[k] = past[k][1:] + [h]
                s = 1.0 / (1.0 + np.exp(-a))
                h = h + (2.0 * s[:, :c] - 1.0) * s[:, c:] * scales[k] + shifts[k]
            logits[:, i] = h @ w_out + b_out
            codes[:, i + r] = np.argmax(logits[:, i] + gumbel[:, i], axis=1)
        return torch.from_numpy(codes[:, r:]), torch.from_numpy(logits)
