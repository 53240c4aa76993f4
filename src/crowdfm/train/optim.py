"""The optimiser and learning-rate schedule both trainers use (`crowdfm.train.flow`, `crowdfm.train.scorer`).

    optimizer, schedule = make_optimizer(params, OptimizerConfig(lr=1e-3, warmup=500), steps=20000)

AdamW; the learning rate rises linearly over `warmup` steps to `lr`, then decays to 0 along a half cosine by
`steps` (`lr_factor`); the gradient norm is clipped to `grad_clip` before every step (the trainer's loop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from crowdfm.errors import ConfigError


@dataclass(frozen=True)
class OptimizerConfig:
    """AdamW, warm-up then cosine decay, gradient clipping."""

    lr: float = 1e-3
    """peak AdamW learning rate"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    warmup: int = 500
    """linear learning-rate warm-up steps before the cosine decay"""
    grad_clip: float = 1.0
    """clip the gradient norm to this value"""

    def __post_init__(self):
        if isinstance(self.warmup, bool) or not (isinstance(self.warmup, int) and self.warmup >= 0):
            raise ConfigError(f"OptimizerConfig.warmup must be an integer >= 0, got {self.warmup!r}")
        for name in ("lr", "grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"OptimizerConfig.{name} must be a positive finite number, got {v!r}")
        v = self.weight_decay
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError(f"OptimizerConfig.weight_decay must be a finite number >= 0, got {v!r}")


def lr_factor(step: int, warmup: int, steps: int) -> float:
    """The learning rate of step `step` (0-based) as a fraction of the peak: (step + 1) / warmup during the
    warm-up, then 0.5 (1 + cos(pi * progress)) with progress going from 0 at `warmup` to 1 at `steps`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def make_optimizer(params, config: OptimizerConfig, steps: int) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over `params` and its schedule (`lr_factor` over `steps`); call schedule.step() after each step."""
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay, foreach=True)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config.warmup, steps))
    return optimizer, schedule
