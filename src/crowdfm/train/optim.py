"""What the trainers share (`crowdfm.train.flow`, `crowdfm.train.scorer`, `crowdfm.train.crowdsurfer`): the
optimiser and learning-rate schedule, the EMA of the weights, and the resume state.

    optimizer, schedule = make_optimizer(params, OptimizerConfig(lr=1e-3, warmup=500), steps=20000)
    save_training_state(out, {**training_state(model, optimizer, schedule, ema, rng), "history": h, "step": s})
    history, step = restore_training(load_training_state(out), model, optimizer, schedule, ema, rng, out)

AdamW; the learning rate rises linearly over `warmup` steps to `lr`, then decays to 0 along a half cosine by
`steps` (`lr_factor`); the gradient norm is clipped to `grad_clip` before every step (the trainer's loop).
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from crowdfm.errors import CheckpointError, ConfigError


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


class EMA:
    """An exponential moving average of a model's parameters (buffers are copied)."""

    def __init__(self, model: nn.Module, decay: float):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay = decay
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for avg, p in zip(self.model.parameters(), model.parameters()):
            avg.lerp_(p, 1 - decay)
        for avg, b in zip(self.model.buffers(), model.buffers()):
            avg.copy_(b)


# ---------------------------------------------------------------------------------------------- resume state
def training_state(model: nn.Module, optimizer: torch.optim.Optimizer, schedule: torch.optim.lr_scheduler.LRScheduler,
                   ema: EMA | None, rng: np.random.Generator) -> dict:
    """The part of a resume state every trainer saves (its own keys go beside: history, step, stage, ...)."""
    return {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "schedule": schedule.state_dict(),
            "ema": ema.model.state_dict() if ema is not None else None,
            "ema_updates": ema.updates if ema is not None else 0, "rng": rng.bit_generator.state}


def restore_training(state: dict, model: nn.Module, optimizer: torch.optim.Optimizer,
                     schedule: torch.optim.lr_scheduler.LRScheduler, ema: EMA | None, rng: np.random.Generator,
                     out: str | os.PathLike) -> tuple[dict, int]:
    """Load a saved resume state (`training_state` plus "history" and "step") back into the model, optimiser,
    schedule, EMA (None: the run keeps none) and rng, in place; returns (history, step). The caller checks the
    model config first and restores its own extra keys. A run with EMA cannot resume one saved without it (the
    error names the folder `out`)."""
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    schedule.load_state_dict(state["schedule"])
    if ema is not None:
        if state.get("ema") is None:
            raise CheckpointError(f"{out}: the saved run trained without EMA; pass ema=False or a new out folder")
        ema.model.load_state_dict(state["ema"])
        ema.updates = state["ema_updates"]
    rng.bit_generator.state = state["rng"]
    return state["history"], state["step"]
