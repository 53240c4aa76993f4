"""Train the CrowdSurfer baseline on the expert dataset (`crowdfm train-crowdsurfer`): the VQ-VAE, then the prior.

    train_crowdsurfer(data="data/expert", out="runs/crowdsurfer")                 # CLI entry point
    fit_crowdsurfer(train_split, val_split, "runs/crowdsurfer", config)           # the same on SplitArrays

Stage "vqvae": batches of expert modes (one valid mode per drawn sample, uniformly, as the flow trains), loss
`crowdfm.models.crowdsurfer.vqvae.vq_loss`. Stage "prior": the VQ-VAE frozen (its exported weights: the EMA when
enabled); every valid expert mode of the training split is encoded to its code sequence once, and each step draws
samples, one valid mode each, and minimises the prior's cross-entropy to its codes given the observation (occupancy
map, pedestrian history, heading: `crowdfm.data.history`). `vqvae_from` takes the VQ-VAE of another CrowdSurfer
checkpoint and skips the first stage (to train a second prior, e.g. the factorised one, against the same codes).

AdamW with warm-up and cosine decay per stage (`crowdfm.train.optim`), optional EMA weights (exported), gradient
clipping. Every `ckpt_every` steps the folder `out` receives the exported model (`model.safetensors`,
`config.json` with meta "stages" = the stages finished), `training_state.pt` (everything needed to resume: stage,
step, model, optimiser, schedule, EMA, RNG states, history), `history.json` and `curves.png`.
Validation: the VQ-VAE's position MSE (m^2), mean waypoint distance of the reconstruction (m) and codebook
perplexity on the validation split; the prior's cross-entropy (nats per code) on it.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from crowdfm.data.history import SplitArrays, load_split
from crowdfm.errors import ConfigError, DataError
from crowdfm.io import atomic_write
from crowdfm.models.checkpoint import (
    check_config,
    load_training_state,
    save_training_state,
)
from crowdfm.models.crowdsurfer.checkpoint import load_crowdsurfer, save_crowdsurfer
from crowdfm.models.crowdsurfer.embedding import EmbeddingConfig
from crowdfm.models.crowdsurfer.model import CrowdSurferModel, CrowdSurferModelConfig
from crowdfm.models.crowdsurfer.pixelcnn import PriorConfig
from crowdfm.models.crowdsurfer.vqvae import VQVAE, vq_loss
from crowdfm.train.flow import TrainResult
from crowdfm.train.optim import EMA, OptimizerConfig, make_optimizer, restore_training, training_state
from crowdfm.train.plots import plot_crowdsurfer_history
from crowdfm.trajectory import DEFAULT_BASIS, mean_waypoint_distance

STAGES = ("vqvae", "prior")


@dataclass
class TrainCrowdSurferConfig:
    """Optimisation settings of `fit_crowdsurfer`."""

    vqvae_steps: int = 2000
    """optimisation steps of the VQ-VAE stage"""
    prior_steps: int = 2000
    """optimisation steps of the prior stage"""
    batch_size: int = 128
    """samples per step (drawn with replacement)"""
    optim: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=3e-4, warmup=200))
    """AdamW, warm-up and cosine decay per stage, gradient clipping (CrowdSurfer's learning rate 3e-4)"""
    ema: bool = True
    """keep an exponential moving average of the weights and export it"""
    ema_decay: float = 0.999
    """EMA decay (ramped up from 0 over the first steps of each stage)"""
    seed: int = 0
    """seed of the data order, mode choice and initial weights"""
    val_every: int = 500
    """steps between validations"""
    val_samples: int = 2048
    """validation samples used (the first ones of the split)"""
    ckpt_every: int = 500
    """steps between checkpoints"""
    progress: bool = True
    """show a tqdm progress bar"""
    vqvae_from: str | None = None
    """a CrowdSurfer checkpoint whose VQ-VAE is used as it is (the first stage is skipped)"""
    model: CrowdSurferModelConfig = field(default_factory=CrowdSurferModelConfig)
    """the model to train"""

    def __post_init__(self):
        for name in ("vqvae_steps", "prior_steps", "batch_size", "val_every", "val_samples", "ckpt_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"TrainCrowdSurferConfig.{name} must be an integer >= 1, got {v!r}")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"TrainCrowdSurferConfig.ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if not isinstance(self.model, CrowdSurferModelConfig):
            raise ConfigError(f"TrainCrowdSurferConfig.model must be a CrowdSurferModelConfig, got {self.model!r}")


def train_crowdsurfer(
    data: str,
    out: str,
    vqvae_steps: int = 2000,
    prior_steps: int = 2000,
    batch_size: int = 128,
    lr: float = 3e-4,
    warmup: int = 200,
    ema: bool = True,
    seed: int = 0,
    val_every: int = 500,
    ckpt_every: int = 500,
    vqvae_from: str | None = None,
    factorised: bool = False,
    resume: bool = True,
    progress: bool = True,
    prior: PriorConfig = PriorConfig(),  # noqa: B008 (a frozen dataclass: tyro makes its fields options)
    embedding: EmbeddingConfig = EmbeddingConfig(),  # noqa: B008
) -> int:
    """Train the CrowdSurfer baseline (VQ-VAE, then its PixelCNN prior) on an expert dataset; export to `out`.

    The defaults are the shipped configuration, sized for ~30 min of one CPU core: a step of batch 128 costs about
    0.25 s (VQ-VAE) and 0.45 s (prior) of CPU time.

    Args:
        data: expert dataset folder (its train and val splits).
        out: output folder (model.safetensors, config.json, training_state.pt, history.json, curves.png).
        vqvae_steps: optimisation steps of the VQ-VAE.
        prior_steps: optimisation steps of the prior.
        batch_size: samples per step.
        lr: peak AdamW learning rate.
        warmup: linear warm-up steps of each stage.
        ema: keep and export an exponential moving average of the weights.
        seed: seed of data order, mode choice and initial weights.
        val_every: steps between validations.
        ckpt_every: steps between checkpoints.
        vqvae_from: use the VQ-VAE of this CrowdSurfer checkpoint and train the prior only.
        factorised: train the public code's factorised prior (zero input) instead of the autoregressive one.
        resume: continue from out/training_state.pt when it exists.
        progress: show a progress bar.
        prior: the prior's architecture.
        embedding: the observation embedding's architecture.
    """
    if factorised:
        prior = PriorConfig(**{**prior.to_dict(), "autoregressive": False})
    config = TrainCrowdSurferConfig(
        vqvae_steps=vqvae_steps, prior_steps=prior_steps, batch_size=batch_size,
        optim=OptimizerConfig(lr=lr, warmup=warmup), ema=ema, seed=seed, val_every=val_every, ckpt_every=ckpt_every,
        progress=progress, vqvae_from=vqvae_from, model=CrowdSurferModelConfig(prior=prior, embedding=embedding))
    history = config.model.history
    train = load_split(data, "train", history, config.model.occupancy, progress=progress)
    val = load_split(data, "val", history, config.model.occupancy, progress=progress)
    fit_crowdsurfer(train, val, out, config, resume=resume, meta={"data": str(data)})
    return 0


# ---------------------------------------------------------------------------------------------- validation
def perplexity(codes: torch.Tensor, codebook_size: int) -> float:
    """exp(entropy) of the code usage over every position of codes (..., L): the number of codebook vectors in
    effective use (1 to codebook_size)."""
    counts = torch.bincount(codes.flatten(), minlength=codebook_size).double()
    p = counts / counts.sum()
    return float(torch.exp(-(p[p > 0] * p[p > 0].log()).sum()))


@torch.no_grad()
def vqvae_metrics(vqvae: VQVAE, modes: torch.Tensor, batch_size: int = 1024) -> dict[str, float]:
    """Reconstruction of expert modes (E, 2, n+1) by the VQ-VAE in eval mode: position MSE (m^2), mean waypoint
    distance (m) between reconstruction and mode (both from the origin), codebook perplexity, codes used."""
    was = vqvae.training
    vqvae.eval()
    mse = dist = 0.0
    codes = []
    for start in range(0, len(modes), batch_size):
        xi = modes[start:start + batch_size]
        out = vqvae(xi)
        mse += float(vq_loss(vqvae, out, xi)[1]["position_mse"]) * len(xi)
        a = DEFAULT_BASIS.positions_torch(out.reconstruction)
        b = DEFAULT_BASIS.positions_torch(xi - xi[..., :1])
        dist += float(mean_waypoint_distance(a, b).sum())
        codes.append(out.codes)
    vqvae.train(was)
    codes = torch.cat(codes)
    return {"position_mse": mse / len(modes), "distance": dist / len(modes),
            "perplexity": perplexity(codes, vqvae.config.codebook_size),
            "codes_used": int(torch.unique(codes).numel())}


@torch.no_grad()
def encode_modes(vqvae: VQVAE, split: SplitArrays, batch_size: int = 1024, progress: bool = False):
    """(codes (E, L) long, sample (E,)) of every valid expert mode of `split`, by the VQ-VAE in eval mode."""
    was = vqvae.training
    vqvae.eval()
    modes, sample = split.all_modes()
    codes = [vqvae.nearest(vqvae.encode(torch.as_tensor(modes[s:s + batch_size])))
             for s in tqdm(range(0, len(modes), batch_size), disable=not progress, desc="encode modes", leave=False)]
    vqvae.train(was)
    return torch.cat(codes), torch.as_tensor(sample)


class ModeCodes:
    """The code sequences of a split's expert modes, grouped by sample: `draw(samples, rng)` -> (B, L), one valid
    mode of each sample, uniformly."""

    def __init__(self, codes: torch.Tensor, sample: torch.Tensor, num_samples: int):
        order = torch.argsort(sample, stable=True)
        self.codes, sample = codes[order], sample[order]
        self.start = torch.searchsorted(sample, torch.arange(num_samples))  # (S,) first mode of each sample
        self.count = torch.bincount(sample, minlength=num_samples)  # (S,)
        if bool((self.count == 0).any()):
            raise DataError(f"sample {int(torch.nonzero(self.count == 0)[0])} has no expert mode")

    def draw(self, samples: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        s = torch.as_tensor(samples)
        pick = torch.as_tensor(np.floor(rng.random(len(samples)) * self.count[s].numpy()).astype(np.int64))
        return self.codes[self.start[s] + pick]


@torch.no_grad()
def prior_nll(model: CrowdSurferModel, split: SplitArrays, codes: ModeCodes, samples: int, batch_size: int,
              seed: int) -> float:
    """Mean cross-entropy (nats per code) of the prior on the first `samples` samples of `split` (modes drawn with
    a fixed seed: comparable over time), in eval mode."""
    was = model.training
    model.eval()
    rng = np.random.default_rng([seed, 2])
    n = min(samples, len(split))
    total = 0.0
    for start in range(0, n, batch_size):
        idx = np.arange(start, min(n, start + batch_size))
        total += float(model.prior_nll(split.inputs(idx), codes.draw(idx, rng))) * len(idx)
    model.train(was)
    return total / n


# ---------------------------------------------------------------------------------------------- the loop
def fit_crowdsurfer(train: SplitArrays, val: SplitArrays | None, out: str | os.PathLike,
                    config: TrainCrowdSurferConfig, resume: bool = True, meta: dict | None = None) -> TrainResult:
    """Train both stages on `train`, validate on `val` (None: no validation), checkpoint into `out`; returns the
    exported model (eval mode), the history and the folder."""
    out = Path(out)
    if len(train) == 0:
        raise DataError("the training split is empty")
    with torch.random.fork_rng(devices=[]):  # seeded initial weights, global RNG state left as it was
        torch.manual_seed(config.seed)
        model = CrowdSurferModel(config.model)
    rng = np.random.default_rng(config.seed)
    history: dict = {stage: {"train": [], "val": []} for stage in STAGES}
    stage, step, done = STAGES[0], 0, []
    if config.vqvae_from is not None:
        source = load_crowdsurfer(config.vqvae_from, need=("vqvae",))
        check_config(config.model.vqvae, source.config.vqvae)
        model.vqvae.load_state_dict(source.vqvae.state_dict())
        stage, done = "prior", ["vqvae"]

    def start_stage(name: str):
        """Optimiser, schedule and EMA of stage `name` (only its parts train)."""
        params = model.vqvae.parameters() if name == "vqvae" else [*model.embedding.parameters(), *model.prior.parameters()]
        model.vqvae.requires_grad_(name == "vqvae")
        optimizer, schedule = make_optimizer(params, config.optim, config.vqvae_steps if name == "vqvae" else config.prior_steps)
        return optimizer, schedule, (EMA(model, config.ema_decay) if config.ema else None)

    optimizer, schedule, ema = start_stage(stage)
    state = load_training_state(out) if resume else None
    if state is not None:
        check_config(config.model, CrowdSurferModelConfig.from_dict(state["model_config"]))
        stage, done = state["stage"], state["done"]
        optimizer, schedule, ema = start_stage(stage)
        history, step = restore_training(state, model, optimizer, schedule, ema, rng, out)

    def exported() -> CrowdSurferModel:
        return ema.model if ema is not None else model

    def checkpoint() -> None:
        save_training_state(out, {
            "model_config": config.model.to_dict(), "stage": stage, "done": done,
            **training_state(model, optimizer, schedule, ema, rng), "history": history, "step": step})
        save_crowdsurfer(exported(), out, {**(meta or {}), "stages": done, "steps": {
            "vqvae": config.vqvae_steps, "prior": config.prior_steps}, "vqvae_from": config.vqvae_from})
        atomic_write(out / "history.json", lambda p: p.write_text(json.dumps(history)))
        plot_crowdsurfer_history(history, out / "curves.png")

    val_modes = torch.as_tensor(val.all_modes()[0][: config.val_samples]) if val is not None else None
    codes = val_codes = None
    while stage != "done":
        steps = config.vqvae_steps if stage == "vqvae" else config.prior_steps
        if stage == "prior" and codes is None:
            frozen = model.vqvae.eval()  # the exported VQ-VAE (copied in at the end of the first stage)
            codes = ModeCodes(*encode_modes(frozen, train, progress=config.progress), len(train))
            val_codes = ModeCodes(*encode_modes(frozen, val), len(val)) if val is not None else None
        bar = tqdm(total=steps, initial=step, disable=not config.progress, desc=f"train {stage}", dynamic_ncols=True)
        while step < steps:
            model.train()
            if stage == "prior":
                model.vqvae.eval()  # frozen: its BatchNorm statistics too
            idx = rng.integers(0, len(train), config.batch_size)
            if stage == "vqvae":
                xi = train.choose_modes(idx, rng)
                loss = vq_loss(model.vqvae, model.vqvae(xi), xi)[0]
            else:
                loss = model.prior_nll(train.inputs(idx), codes.draw(idx, rng))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], config.optim.grad_clip)
            optimizer.step()
            schedule.step()
            if ema is not None:
                ema.update(model)
            step += 1
            history[stage]["train"].append(loss.item())
            if val is not None and (step % config.val_every == 0 or step == steps):
                if stage == "vqvae":
                    m = vqvae_metrics(exported().vqvae, val_modes)
                else:
                    m = {"nll": prior_nll(exported(), val, val_codes, config.val_samples, config.batch_size, config.seed)}
                history[stage]["val"].append({"step": step, **m})
            if step == steps:  # the stage is done: the next one starts from its exported weights
                done = [*done, stage]
                if stage == "vqvae":
                    model.vqvae.load_state_dict(exported().vqvae.state_dict())
            if step % config.ckpt_every == 0 or step == steps:
                checkpoint()
            bar.update(1)
            bar.set_postfix(loss=f"{history[stage]['train'][-1]:.4f}")
        bar.close()
        if stage == "vqvae":
            stage, step = "prior", 0
            optimizer, schedule, ema = start_stage(stage)
        else:
            stage = "done"
    return TrainResult(copy.deepcopy(exported()).eval(), history, out)  # a finished run resumed: its files are there
