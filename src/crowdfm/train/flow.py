"""Train the flow model on an expert dataset (`crowdfm train-flow`).

    train_flow(data="data/expert", out="runs/flow", steps=20000)      # CLI entry point
    fit_flow(train_set, val_set, "runs/flow", TrainFlowConfig(...))   # the same on Dataset objects

Each dataset item is a dict with the Observation fields, `expert_coeffs (M, 2, n+1)` and
`expert_mask (M,)` (at least one True); every time an item is drawn one of its valid expert modes is
chosen at random (seeded). The normaliser is fitted on the training split before the first step.
AdamW with linear warm-up then cosine decay; optional EMA weights (those are exported). Every
`ckpt_every` steps the folder `out` receives the exported model (`model.safetensors`, `config.json`,
see `crowdfm.models.checkpoint`), `training_state.pt` (everything needed to resume bit for bit:
model, optimiser, schedule, EMA, step, RNG states), `history.json` and `loss.png`.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset
from tqdm import tqdm

from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.io import atomic_write
from crowdfm.models.checkpoint import check_config, load_training_state, save_model, save_training_state
from crowdfm.models.flow import COUPLINGS, FlowModel, FlowModelConfig, cfm_loss, reflow_loss
from crowdfm.models.inputs import INPUT_KEYS, inputs_from_dict
from crowdfm.train.optim import EMA, OptimizerConfig, make_optimizer, restore_training, training_state
from crowdfm.train.plots import plot_flow_history


@dataclass
class TrainFlowConfig:
    """Optimisation settings of `fit_flow`."""

    steps: int = 20000
    """total optimisation steps"""
    batch_size: int = 256
    """samples per step (drawn with replacement)"""
    optim: OptimizerConfig = field(default_factory=OptimizerConfig)
    """AdamW, warm-up and cosine decay, gradient clipping (`crowdfm.train.optim`)"""
    ema: bool = True
    """keep an exponential moving average of the weights and export it"""
    ema_decay: float = 0.999
    """EMA decay (ramped up from 0 over the first steps)"""
    seed: int = 0
    """seed of the data order, expert-mode choice, noise and initial weights"""
    coupling: str = "independent"
    """noise-data coupling: "independent" (the paper) or "ot" (minibatch optimal transport)"""
    val_every: int = 500
    """steps between validation losses"""
    val_samples: int = 2048
    """validation items used (the first ones of the split)"""
    ckpt_every: int = 1000
    """steps between checkpoints"""
    norm_samples: int = 20000
    """training items used to fit the normaliser"""
    progress: bool = True
    """show a tqdm progress bar"""
    model: FlowModelConfig = field(default_factory=FlowModelConfig)
    """the model to train"""
    reflow_steps: int = 0
    """0: learn the expert data (CFM). N >= 1: reflow: learn the noise -> sample map of the `init` model integrated
    with N Euler steps (straight paths, so the trained flow needs fewer steps for the same samples; `init` required)"""
    init: str | None = None
    """a flow checkpoint folder whose weights and normaliser start the training (fine-tuning; "shipped": the
    package's flow); its architecture is used, and `model` must be the default or equal to it. None: fresh
    weights and a normaliser fitted on the training split"""

    def __post_init__(self):
        for name in ("steps", "batch_size", "val_every", "val_samples", "ckpt_every", "norm_samples"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.optim, OptimizerConfig):
            raise ConfigError(f"optim must be an OptimizerConfig, got {self.optim!r}")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if isinstance(self.reflow_steps, bool) or not isinstance(self.reflow_steps, int) or self.reflow_steps < 0:
            raise ConfigError(f"reflow_steps must be an integer >= 0, got {self.reflow_steps!r}")
        if self.reflow_steps and self.init is None:
            raise ConfigError(f"reflow_steps={self.reflow_steps} distils a trained flow: give init (a checkpoint "
                              "folder or \"shipped\")")
        if self.reflow_steps and self.coupling != "independent":
            raise ConfigError(f"reflow_steps pairs each noise draw with the teacher's sample; coupling must be "
                              f"\"independent\", got {self.coupling!r}")
        if self.coupling not in COUPLINGS:
            raise ConfigError(f"coupling must be one of {COUPLINGS}, got {self.coupling!r}")


@dataclass
class TrainResult:
    model: FlowModel
    """the exported model (EMA weights when enabled), in eval mode"""
    history: dict
    """{"train": [loss per step], "val": [[step, loss], ...]}"""
    out: Path
    """the output folder"""


def train_flow(
    data: str,
    out: str,
    steps: int = 20000,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    warmup: int = 500,
    ema: bool = True,
    ema_decay: float = 0.999,
    seed: int = 0,
    coupling: Literal["independent", "ot"] = "independent",
    val_every: int = 500,
    ckpt_every: int = 1000,
    resume: bool = True,
    progress: bool = True,
    model: FlowModelConfig = FlowModelConfig(),
    init: str | None = None,
    reflow_steps: int = 0,
    torch_threads: int | None = None,
) -> TrainResult:
    """Train the flow model on an expert dataset and export it to `out`.

    Args:
        data: expert dataset folder (train and val splits); from Python also a Dataset or a (train, val) pair.
        out: output folder (model.safetensors, config.json, training_state.pt, history.json, loss.png).
        steps: total optimisation steps.
        batch_size: samples per step.
        lr: peak AdamW learning rate.
        weight_decay: AdamW weight decay.
        warmup: linear learning-rate warm-up steps before the cosine decay.
        ema: keep and export an exponential moving average of the weights.
        ema_decay: EMA decay.
        seed: seed of data order, expert-mode choice, noise and initial weights.
        coupling: "independent" (the paper) or "ot" (minibatch optimal-transport coupling).
        val_every: steps between validation losses.
        ckpt_every: steps between checkpoints.
        resume: continue from out/training_state.pt when it exists.
        progress: show a progress bar.
        model: the model architecture.
        init: fine-tune: a flow checkpoint folder (or "shipped") whose weights and normaliser start the training;
            its architecture is used (the model options must be left at their defaults or equal it).
        reflow_steps: 0: learn the expert data; N >= 1: reflow the `init` model (learn where its N-step Euler
            sampler carries each noise draw: straighter paths, fewer sampling steps for the same samples).
        torch_threads: torch intra-op threads (None: torch's default, one per core). On a machine whose cores are
            busy with other jobs use 1: torch's threads wait for each other and a step can take 5-10x longer.
    """
    config = TrainFlowConfig(
        steps=steps, batch_size=batch_size, optim=OptimizerConfig(lr=lr, weight_decay=weight_decay, warmup=warmup), ema=ema,
        ema_decay=ema_decay, seed=seed, coupling=coupling, val_every=val_every, ckpt_every=ckpt_every,
        progress=progress, model=copy.deepcopy(model), init=init, reflow_steps=reflow_steps,
    )
    train_set, val_set = _open_datasets(data)
    if torch_threads is None:
        return fit_flow(train_set, val_set, out, config, resume=resume)
    from crowdfm.threads import torch_threads as threads

    with threads(torch_threads):
        return fit_flow(train_set, val_set, out, config, resume=resume)


def _open_datasets(data) -> tuple[Dataset, Dataset | None]:
    if isinstance(data, tuple):
        return data
    if isinstance(data, Dataset):
        return data, None
    from crowdfm.data.dataset import ExpertDataset

    return ExpertDataset(data, split="train"), ExpertDataset(data, split="val")


# ---------------------------------------------------------------------------------------------- batches
def collate(items: list[dict], rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Dataset items -> model inputs plus "xi" (B, 2, n+1): one valid expert mode per item, chosen with `rng`."""
    coeffs = np.stack([np.asarray(it["expert_coeffs"], np.float32) for it in items])  # (B, M, 2, n+1)
    mask = np.stack([np.asarray(it["expert_mask"], bool) for it in items])  # (B, M)
    empty = np.flatnonzero(~mask.any(axis=1))
    if empty.size:
        raise DataError(f"dataset item {empty[0]} of the batch has no valid expert mode (expert_mask all False)")
    scores = np.where(mask, rng.random(mask.shape), -1.0)  # a uniform choice among the valid modes
    chosen = coeffs[np.arange(len(items)), scores.argmax(axis=1)]  # (B, 2, n+1)
    batch = inputs_from_dict({k: np.stack([np.asarray(it[k]) for it in items]) for k in INPUT_KEYS})
    batch["xi"] = torch.as_tensor(chosen)
    return batch


def fit_normalizer(model: FlowModel, dataset: Dataset, num_items: int, rng: np.random.Generator) -> None:
    """Fit the model's normaliser on up to `num_items` random items (every valid expert mode of each)."""
    idx = rng.choice(len(dataset), size=min(num_items, len(dataset)), replace=False)
    items = [dataset[int(i)] for i in idx]
    coeffs = np.stack([np.asarray(it["expert_coeffs"], np.float32) for it in items])  # (S, M, 2, n+1)
    mask = np.stack([np.asarray(it["expert_mask"], bool) for it in items])  # (S, M)
    inputs = inputs_from_dict({k: np.stack([np.asarray(it[k]) for it in items]) for k in INPUT_KEYS})
    model.normalizer.fit(torch.as_tensor(coeffs[mask]), inputs)


def initial_model(config: TrainFlowConfig) -> FlowModel:
    """The model `config.init` names, to fine-tune; `config.model` becomes its architecture (CheckpointError
    naming the field when `config.model` is set to something else)."""
    from crowdfm.models.checkpoint import load_model

    directory = _init_dir(config.init)
    if not (directory / "config.json").is_file():
        raise CheckpointError(f"init {config.init!r}: {directory} holds no flow checkpoint (config.json); give a "
                              "folder written by train-flow, or \"shipped\"")
    model = load_model(directory)
    if config.model != FlowModelConfig():
        check_config(config.model, model.config)
    config.model = copy.deepcopy(model.config)
    return model.train().requires_grad_(True)


def training_meta(config: TrainFlowConfig) -> dict:
    """How the exported model was made (written into its config.json as meta.training): the optimisation settings
    and, for a fine-tuned model, the SHA-256 of the weights it started from."""
    from dataclasses import asdict

    meta = {k: v for k, v in asdict(config).items() if k not in ("model", "progress")}
    if config.init is not None:
        from crowdfm.models.checkpoint import FORMAT, HASH_KEY, read_checkpoint_json

        directory = _init_dir(config.init)
        meta["init_sha256"] = read_checkpoint_json(directory, FORMAT).get(HASH_KEY)
    return meta


def _init_dir(init: str) -> Path:
    from crowdfm.paths import WEIGHTS_DIR

    return WEIGHTS_DIR / "flow" if init == "shipped" else Path(init)


# ---------------------------------------------------------------------------------------------- the loop
def fit_flow(train_set: Dataset, val_set: Dataset | None, out: str | os.PathLike, config: TrainFlowConfig, resume: bool = True) -> TrainResult:
    """Train on `train_set`, validate on `val_set` (None: no validation), checkpoint into `out`."""
    out = Path(out)
    if len(train_set) == 0:
        raise DataError("the training split is empty")
    if config.init is not None:
        model = initial_model(config)
    else:
        with torch.random.fork_rng(devices=[]):  # seeded initial weights, global RNG state left as it was
            torch.manual_seed(config.seed)
            model = FlowModel(config.model)
    teacher = copy.deepcopy(model).eval().requires_grad_(False) if config.reflow_steps else None
    rng = np.random.default_rng(config.seed)
    noise = torch.Generator().manual_seed(config.seed)
    optimizer, schedule = make_optimizer(model.parameters(), config.optim, config.steps)
    ema = EMA(model, config.ema_decay) if config.ema else None
    history: dict = {"train": [], "val": []}
    step = 0

    state = load_training_state(out) if resume else None
    if state is not None:
        check_config(config.model, FlowModelConfig.from_dict(state["model_config"]))
        history, step = restore_training(state, model, optimizer, schedule, ema, rng, out)
        noise.set_state(state["noise"])
    else:
        if config.init is None:  # a fine-tuned model keeps the normaliser it was trained with
            fit_normalizer(model, train_set, config.norm_samples, np.random.default_rng([config.seed, 1]))
        if ema is not None:
            ema.update(model)

    def exported() -> FlowModel:
        return ema.model if ema is not None else model

    meta = {"training": training_meta(config)}

    def checkpoint() -> None:
        save_training_state(out, {
            "model_config": config.model.to_dict(), **training_state(model, optimizer, schedule, ema, rng),
            "noise": noise.get_state(), "history": history, "step": step,
        })
        save_model(exported(), out, meta)
        atomic_write(out / "history.json", lambda p: p.write_text(json.dumps(history)))
        plot_flow_history(history, out / "loss.png")

    bar = tqdm(total=config.steps, initial=step, disable=not config.progress, desc="train-flow", dynamic_ncols=True)
    while step < config.steps:
        model.train()
        batch = collate([train_set[int(i)] for i in rng.integers(0, len(train_set), config.batch_size)], rng)
        loss = flow_loss(model, teacher, batch, noise, config)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
        optimizer.step()
        schedule.step()
        if ema is not None:
            ema.update(model)
        step += 1
        history["train"].append(loss.item())
        if val_set is not None and (step % config.val_every == 0 or step == config.steps):
            history["val"].append([step, validation_loss(exported(), val_set, config, teacher)])
        if step % config.ckpt_every == 0 or step == config.steps:
            checkpoint()
        bar.update(1)
        bar.set_postfix(loss=f"{history['train'][-1]:.4f}", val=f"{history['val'][-1][1]:.4f}" if history["val"] else "-")
    bar.close()
    if state is not None and state["step"] >= config.steps:
        save_model(exported(), out, meta)  # a finished run: make sure the export is there
    return TrainResult(exported().eval(), history, out)


def flow_loss(model: FlowModel, teacher: FlowModel | None, batch: dict, noise: torch.Generator,
              config: TrainFlowConfig) -> torch.Tensor:
    """The training objective: the CFM loss on the expert data, or with a teacher the reflow loss."""
    if teacher is None:
        return cfm_loss(model, batch, noise, config.coupling)
    return reflow_loss(model, teacher, batch, noise, config.reflow_steps)


@torch.no_grad()
def validation_loss(model: FlowModel, val_set: Dataset, config: TrainFlowConfig, teacher: FlowModel | None = None) -> float:
    """The training loss (CFM, or reflow with `teacher`) on the first `val_samples` items, with fixed mode choices
    and noise (comparable over time)."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng([config.seed, 2])
    noise = torch.Generator().manual_seed(config.seed + 2)
    n = min(config.val_samples, len(val_set))
    total = 0.0
    for start in range(0, n, config.batch_size):
        idx = range(start, min(n, start + config.batch_size))
        batch = collate([val_set[i] for i in idx], rng)
        total += float(flow_loss(model, teacher, batch, noise, config)) * len(idx)
    model.train(was_training)
    return total / n
