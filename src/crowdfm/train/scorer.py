"""Train the learned scorer on real human walking (`crowdfm train-scorer`, paper III-D.2).

    train_scorer(human=("biwi_eth.txt", ...), out="runs/scorer", flow="runs/flow")       # CLI entry point
    fit_scorer(train_set, val_set, "runs/scorer", TrainScorerConfig(...), flow_model)    # the loop itself

The samples and their K candidates are human candidate sets (`crowdfm.train.candidates`: made by the `crowdfm`
planner's own pipeline in a world scaled to the person's speed, cached).

Training. Label = the candidate closest to the human future (mean distance over the N sample times);
loss = cross-entropy + lam * softmax-weighted residual (`crowdfm.models.scorer.scorer_loss`). Options:
`label_temperature` > 0 replaces the one-hot label by soft targets softmax(-distance / temperature) (their
argmax is still the label); `choose_free` learns the choice the planners make, among the collision-free
candidates (`crowdfm.planning.selection.choosable`; the label is the closest of those, the scorer still sees all
K); `mirror` adds every sample's mirror image (`CandidateSet.mirrored`). Validation holds out whole people
(`CandidateSet.split_by_person`), so the overlapping windows of one walk never sit on both sides. The scorer's
context encoder and normaliser start from the flow model's (the paper borrows them) and are fine-tuned. AdamW,
warm-up then cosine decay (`crowdfm.train.optim`). Every `ckpt_every` steps `out` receives the scorer
(`model.safetensors`, `config.json`, see `crowdfm.models.scorer_checkpoint`), `training_state.pt` (resume bit
for bit), `history.json` and `curves.png`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from crowdfm.data.human import scene_name
from crowdfm.errors import ConfigError, DataError
from crowdfm.io import atomic_write
from crowdfm.models.checkpoint import check_config, load_training_state, save_training_state
from crowdfm.models.flow import FlowModel
from crowdfm.models.scorer import Scorer, ScorerConfig, path_distance, scorer_loss
from crowdfm.models.scorer_checkpoint import save_scorer
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.selection import choosable
from crowdfm.train.candidates import (
    CandidateConfig,
    CandidateSet,
    attach_history,
    cost_and_free,
    load_candidates,
    load_flow,
)
from crowdfm.train.optim import OptimizerConfig, make_optimizer, restore_training, training_state
from crowdfm.train.plots import plot_scorer_history
from crowdfm.trajectory import DEFAULT_BASIS


@dataclass(frozen=True)
class TrainScorerConfig:
    """Optimisation settings of `fit_scorer` (and the people `train-scorer` and `hlp` hold out for validation)."""

    steps: int = 3000
    """total optimisation steps"""
    batch_size: int = 32
    """samples (each with its K candidates) per step, drawn with replacement"""
    optim: OptimizerConfig = field(default_factory=lambda: OptimizerConfig(lr=3e-4, warmup=100))
    """AdamW, warm-up and cosine decay, gradient clipping (`crowdfm.train.optim`)"""
    lam: float = 0.1
    """weight of the softmax-weighted optimizer cost in the loss"""
    label_temperature: float = 0.1
    """0: the hard label (the closest candidate, the paper); > 0: soft targets softmax(-distance / this), in
    metres of the speed-scaled world (`crowdfm.models.scorer.scorer_loss`); 0.1 lowered the leave-one-scene-out
    HLP by 0.015-0.03 m in every scene but eth, where it was equal"""
    mirror: bool = False
    """train on every sample and its mirror image (y -> -y): twice the scenes, no left/right preference"""
    choose_free: bool = False
    """learn the choice the planners make: among the `choosable` candidates (collision-free first), with the
    label the closest of those; the scorer still sees all K (needs `CandidateSet.free`)"""
    val_fraction: float = 0.1
    """fraction of the people held out for validation (`CandidateSet.split_by_person`)"""
    val_every: int = 250
    """steps between validations"""
    ckpt_every: int = 500
    """steps between checkpoints"""
    eval_batch: int = 128
    """samples per forward pass in validation"""
    init_from_flow: bool = True
    """start the context encoder and normaliser from the flow model's (else: fresh, normaliser fitted)"""
    freeze_encoder: bool = False
    """keep the context encoder as it starts (the flow's, learnt on the expert data): only the trajectory
    encoder, the modality embeddings, the fusion Transformer and the head are trained"""
    seed: int = 0
    """seed of the initial weights and the data order"""
    model: ScorerConfig = field(default_factory=ScorerConfig)
    """the scorer to train"""

    def __post_init__(self):
        for name in ("steps", "batch_size", "val_every", "ckpt_every", "eval_batch"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"TrainScorerConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("lam", "label_temperature"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"TrainScorerConfig.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.val_fraction) and 0 <= self.val_fraction < 1):
            raise ConfigError(f"TrainScorerConfig.val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if not isinstance(self.optim, OptimizerConfig):
            raise ConfigError(f"TrainScorerConfig.optim must be an OptimizerConfig, got {self.optim!r}")


@dataclass
class TrainScorerResult:
    scorer: Scorer
    """the trained scorer, in eval mode"""
    history: dict
    """{"train": [loss per step], "val": [{"step", "loss", "accuracy", "hlp", "best_of_k"}, ...]}"""
    out: Path
    """the output folder"""


def _batch(cands: CandidateSet, idx, choose_free: bool = False) -> tuple[dict, torch.Tensor, torch.Tensor,
                                                                         torch.Tensor, torch.Tensor | None, dict | None]:
    """inputs, candidates (B, K, 2, n+1), residual (B, K), future (B, N, 2) of the samples idx, the mask
    (B, K) of the candidates the loss chooses among (None: all) and the history batch (None: not attached)."""
    mask = torch.as_tensor(choosable(cands.free[idx])) if choose_free else None
    return (cands.inputs(idx), torch.as_tensor(cands.candidates[idx]), torch.as_tensor(cands.residual[idx]),
            torch.as_tensor(cands.future[idx]), mask, cands.history_batch(idx))


def selector_logits(scorer: nn.Module, inputs: dict, candidates: torch.Tensor, past: dict | None) -> torch.Tensor:
    """The logits (B, K) of a selector on candidates (B, K, 2, n+1), given the history batch `past` only when
    there is one (a scorer without history, or any other selector module, takes (inputs, candidates))."""
    return scorer(inputs, candidates) if past is None else scorer(inputs, candidates, None, past)


def _loss(logits: torch.Tensor, paths: torch.Tensor, residual: torch.Tensor, future: torch.Tensor,
          mask: torch.Tensor | None, lam: float, temperature: float) -> torch.Tensor:
    """`scorer_loss` of logits (B, K) computed over all K candidates (paths (B, K, N, 2)), restricted to those
    of `mask` (B, K)."""
    if mask is not None:
        logits = logits.masked_fill(~mask, float("-inf"))
    return scorer_loss(logits, paths, future, residual, lam, mask, temperature)


@torch.no_grad()
def evaluate(scorer: Scorer, cands: CandidateSet, lam: float, batch_size: int = 128, temperature: float = 0.0,
             choose_free: bool = False) -> dict:
    """Mean loss (`scorer_loss` with lam and temperature), accuracy (the top logit is the label), HLP of the top
    logit and the best-of-K HLP (metres); with choose_free all four among the `choosable` candidates."""
    was_training = scorer.training
    scorer.eval()
    sums = {"loss": 0.0, "accuracy": 0.0, "hlp": 0.0, "best_of_k": 0.0}
    for start in range(0, len(cands), batch_size):
        idx = np.arange(start, min(len(cands), start + batch_size))
        inputs, xi, residual, future, mask, past = _batch(cands, idx, choose_free)
        logits = selector_logits(scorer, inputs, xi, past)  # (B, K)
        paths = DEFAULT_BASIS.positions_torch(xi)  # (B, K, N, 2)
        sums["loss"] += float(_loss(logits, paths, residual, future, mask, lam, temperature)) * len(idx)
        dist = path_distance(paths, future, mask) / torch.as_tensor(cands.scale[idx])[:, None]  # (B, K) metres
        if mask is not None:
            logits = logits.masked_fill(~mask, float("-inf"))
        top = logits.argmax(dim=1)
        sums["accuracy"] += float((top == dist.argmin(dim=1)).sum())
        sums["hlp"] += float(dist.gather(1, top[:, None]).sum())
        sums["best_of_k"] += float(dist.min(dim=1).values.sum())
    scorer.train(was_training)
    return {k: v / len(cands) for k, v in sums.items()}


def _init_scorer(config: TrainScorerConfig, train: CandidateSet, flow: FlowModel | None) -> Scorer:
    scorer = Scorer(config.model)
    if config.init_from_flow:
        if flow is None:
            raise ConfigError("init_from_flow needs the flow model; pass flow= or set init_from_flow=False")
        check = asdict(flow.config.encoder)
        if asdict(config.model.encoder) != check:
            raise ConfigError(f"init_from_flow: the scorer's encoder {asdict(config.model.encoder)} differs from the "
                              f"flow's {check}; use the flow's EncoderConfig or init_from_flow=False")
        scorer.encoder.load_state_dict(flow.encoder.state_dict())
        scorer.normalizer.load_state_dict(flow.normalizer.state_dict())
    else:
        scorer.normalizer.fit(torch.as_tensor(train.candidates).flatten(0, 1), train.inputs())
    return scorer


def fit_scorer(train: CandidateSet, val: CandidateSet | None, out: str | os.PathLike, config: TrainScorerConfig,
               flow: FlowModel | None = None, resume: bool = True, meta: dict | None = None,
               progress: bool = True) -> TrainScorerResult:
    """Train on `train`, validate on `val` (None: no validation), checkpoint into `out` (meta goes into the
    scorer's config.json, beside the settings that made it); `progress`: a tqdm bar."""
    out = Path(out)
    if len(train) == 0:
        raise DataError("the scorer's training split is empty")
    training = {k: v for k, v in asdict(config).items() if k != "model"}
    meta = {**(meta or {}), "training": training}  # the settings that made it, beside the architecture
    if config.choose_free and (train.free is None or (val is not None and val.free is None)):
        raise ConfigError("choose_free needs the candidate sets' `free` masks (set them from `cost_and_free`)")
    if config.model.history and (train.history is None or (val is not None and val.history is None)):
        raise ConfigError("model.history needs the candidate sets' history (`crowdfm.train.candidates.attach_history`)")
    if config.mirror:
        train = CandidateSet.concat([train, train.mirrored()])
    with torch.random.fork_rng(devices=[]):  # seeded weights and dropout; the global RNG state is left alone
        torch.manual_seed(config.seed)
        scorer = _init_scorer(config, train, flow)
        scorer.encoder.requires_grad_(not config.freeze_encoder)
        rng = np.random.default_rng(config.seed)
        trained = [p for p in scorer.parameters() if p.requires_grad]
        optimizer, schedule = make_optimizer(trained, config.optim, config.steps)
        history: dict = {"train": [], "val": []}
        step = 0
        state = load_training_state(out) if resume else None
        if state is not None:
            check_config(config.model, ScorerConfig(**state["model_config"]))
            history, step = restore_training(state, scorer, optimizer, schedule, None, rng, out)
            torch.set_rng_state(state["torch_rng"])

        def checkpoint() -> None:
            save_training_state(out, {
                "model_config": asdict(config.model), **training_state(scorer, optimizer, schedule, None, rng),
                "torch_rng": torch.get_rng_state(), "history": history, "step": step,
            })
            save_scorer(scorer, out, meta)
            atomic_write(out / "history.json", lambda p: p.write_text(json.dumps(history)))
            plot_scorer_history(history, out / "curves.png")

        bar = tqdm(total=config.steps, initial=step, disable=not progress, desc="train-scorer", dynamic_ncols=True)
        while step < config.steps:
            scorer.train()
            inputs, xi, residual, future, mask, past = _batch(
                train, rng.integers(0, len(train), config.batch_size), config.choose_free)
            loss = _loss(selector_logits(scorer, inputs, xi, past), DEFAULT_BASIS.positions_torch(xi), residual, future,
                         mask, config.lam, config.label_temperature)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(trained, config.optim.grad_clip)
            optimizer.step()
            schedule.step()
            step += 1
            history["train"].append(loss.item())
            if val is not None and (step % config.val_every == 0 or step == config.steps):
                history["val"].append({"step": step, **evaluate(scorer, val, config.lam, config.eval_batch,
                                                                     config.label_temperature, config.choose_free)})
            if step % config.ckpt_every == 0 or step == config.steps:
                checkpoint()
            bar.update(1)
            last = history["val"][-1] if history["val"] else None
            bar.set_postfix(loss=f"{history['train'][-1]:.3f}", val_acc=f"{last['accuracy']:.2f}" if last else "-",
                            val_hlp=f"{last['hlp']:.2f}" if last else "-")
        bar.close()
        if state is not None and state["step"] >= config.steps:
            save_scorer(scorer, out, meta)  # a finished run: make sure the export is there
    return TrainScorerResult(scorer.eval(), history, out)


# ---------------------------------------------------------------------------------------------- entry point
def train_scorer(
    human: tuple[str, ...],
    out: str,
    flow: str | None = None,
    cache: str | None = None,
    exclude_scene: str | None = None,
    train: TrainScorerConfig = TrainScorerConfig(),
    candidates: CandidateConfig = CandidateConfig(),
    resume: bool = True,
    progress: bool = True,
) -> TrainScorerResult:
    """Train the learned scorer on human trajectories and export it to `out`.

    Args:
        human: ETH/UCY trajectory files (tab-separated frame, id, x, y).
        out: output folder (model.safetensors, config.json, training_state.pt, history.json, curves.png).
        flow: flow checkpoint folder that makes the candidates (default: the shipped one).
        cache: candidate cache folder (default: OUT/cache); reused by any run with the same flow and settings.
        exclude_scene: leave out the files of this scene (eth, hotel, zara, univ), e.g. to test on it.
        train: the optimisation (steps, batch size, optimiser, loss, validation, the scorer's architecture).
        candidates: how the candidates are made: the crowdfm planner (K, guidance, projection, its cost function
            for choose_free) and the human samples (stride, speeds).
        resume: continue from OUT/training_state.pt when it exists.
        progress: show progress bars.
    """
    files = tuple(p for p in human if exclude_scene is None or scene_name(p) != exclude_scene)
    if not files:
        raise ConfigError(f"exclude_scene={exclude_scene!r} leaves none of the human files {list(human)}")
    flow_model, fingerprint = load_flow(flow)
    cands = load_candidates(files, flow_model, fingerprint, candidates, cache or Path(out) / "cache", progress)
    if train.model.history:
        attach_history(cands, files, candidates, train.model.past_times)
    if train.choose_free:
        cands.free = cost_and_free(cands, candidates.planner.cost_function())[1]
    train_set, val_set = cands.split_by_person(train.val_fraction)
    meta = {"flow": fingerprint, "flow_dir": str(flow or WEIGHTS_DIR / "flow"), "files": [Path(p).stem for p in files],
            "scenes": sorted(set(cands.scene.tolist())), "samples": len(cands), "candidates": asdict(candidates)}
    return fit_scorer(train_set, val_set, out, train, flow_model, resume=resume, meta=meta, progress=progress)
