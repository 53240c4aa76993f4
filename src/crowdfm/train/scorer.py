"""Train the learned scorer on real human walking (`crowdfm train-scorer`, paper III-D.2).

    train_scorer(human=("biwi_eth.txt", ...), out="runs/scorer", flow="runs/flow")     # CLI entry point
    cands = load_candidates(files, flow_model, CandidateConfig(), "runs/scorer/cache")  # the cached candidates
    fit_scorer(train_set, val_set, "runs/scorer", TrainScorerConfig(...), flow_model)   # the loop itself

Candidates. Every ETH/UCY sample (`crowdfm.data.human`, every `stride`-th frame step, people slower than
`min_speed` over the horizon left out) gets K candidates made exactly as the `crowdfm` planner makes them:
the frozen flow model encodes the person's observation, draws K trajectories with collision guidance, and
the PRIEST projection refines them (which also gives each one's residual, the "optimizer cost"). They are
generated once and cached under `cache/<file>-<key>/` in chunks of `CHUNK` samples (npz, each written
atomically, so a killed run resumes at the last finished chunk); the key hashes the flow checkpoint's files,
the human file's bytes and every candidate setting, so a new flow or setting never reuses stale candidates.
Each sample's noise comes from its own generator seeded by (seed, file, sample index): the candidates do
not depend on chunking or on which other files are loaded.

Human speed. People walk faster (~1.3 m/s, up to ~2.5 m/s in ETH) than the robot (the expert data cruise at
`CEMConfig.desired_speed` = 1 m/s, v_max = 1 m/s), and some walk slower. Each sample is therefore made in a
world scaled by s = clip(speed_reference / u, *scale_range), u being the person's *current* speed (what a
planner could know; the future is never used): there the person walks at the robot's speed, and the whole
`crowdfm` pipeline runs unchanged in it: the flow, its guidance, the projection with the robot's bounds, and
later the cost function and the scorer. This is a planner configured at the person's speed (every length of
the robot's configuration scaled by 1/s) with the flow seeing the robot-speed world it was trained on. The
cache stores the scaled world (observation, future, candidates) and s; HLP distances are reported in metres of
the real world (scaled distance / s). Every selector (scorer, cost function, the best-of-K floor) picks from the
very same cached candidate sets, so the comparison between them is fair.

Training. Label = the candidate closest to the human future (mean distance over the N sample times);
loss = cross-entropy + lam * softmax-weighted residual (`crowdfm.models.scorer.scorer_loss`). Options:
`label_temperature` > 0 replaces the one-hot label by soft targets softmax(-distance / temperature) (their
argmax is still the label); `choose_free` learns the choice the planners make, among the collision-free
candidates (`choosable`; the label is the closest of those, the scorer still sees all K); `mirror` adds every
sample's mirror image (`CandidateSet.mirrored`). Validation
holds out whole people (a hash of file and pedestrian id), so the overlapping windows of one walk never sit on
both sides. The scorer's context encoder and normaliser start from the flow model's (the paper borrows them)
and are fine-tuned. AdamW, warm-up then cosine decay. Every `ckpt_every` steps `out` receives the scorer
(`model.safetensors`, `config.json`, see `crowdfm.models.scorer_checkpoint`), `training_state.pt` (resume bit
for bit), `history.json` and `curves.png`.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import zlib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from crowdfm.data.human import HumanConfig, human_samples, scene_name
from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.io import atomic_write, file_sha256
from crowdfm.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, check_config, load_model
from crowdfm.models.checkpoint import load_training_state, save_training_state
from crowdfm.models.flow import FlowModel
from crowdfm.models.inputs import inputs_from_dict
from crowdfm.models.scorer import Scorer, ScorerConfig, path_distance, scorer_loss
from crowdfm.models.scorer_checkpoint import save_scorer
from crowdfm.observation import MIRROR_SIGNS, Observation
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.crowdfm_planner import CrowdFMConfig, CrowdFMPlanner
from crowdfm.planning.guidance import GuidanceConfig
from crowdfm.planning.projection import ProjectionConfig
from crowdfm.planning.selection import CostFunction
from crowdfm.trajectory import DEFAULT_BASIS

CHUNK = 128
"""samples per cache file"""
CACHE_VERSION = 2
"""bumped when the cache layout or the generation procedure changes"""
HUMAN = HumanConfig()
"""how human samples are made (the data module's defaults)"""
OBS_KEYS = tuple(f.name for f in fields(Observation))
_ROW_KEYS = ("future", "speed", "scale", "candidates", "residual", "ped_id", "frame", "source", "scene")


# ---------------------------------------------------------------------------------------------- candidates
@dataclass(frozen=True)
class CandidateConfig:
    """How the K candidates of a human sample are made (the same candidates for every selector)."""

    num_candidates: int = 64
    """K, trajectories drawn per sample"""
    flow_steps: int = 5
    """Euler steps of the flow ODE (the planner's default)"""
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    """collision guidance of the sampler (the planner's default)"""
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    """the projection (the robot's, applied in the speed-scaled world)"""
    speed_reference: float = 1.0
    """the speed the person walks at in the scaled world, m/s: the robot's cruising speed"""
    scale_range: tuple[float, float] = (0.4, 2.0)
    """bounds of the scale s = speed_reference / current speed (people at 0.5 .. 2.5 m/s are matched exactly)"""
    stride: int = 5
    """keep every stride-th frame step of each file (consecutive samples overlap by 12 of 13 future frames)"""
    min_speed: float = 0.2
    """leave out samples whose mean speed over the horizon is below this, m/s (people standing)"""
    seed: int = 0
    """seed of the flow's noise (per sample: seed, file, sample index)"""

    def __post_init__(self):
        for name in ("num_candidates", "flow_steps", "stride"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"CandidateConfig.{name} must be an integer >= 1, got {v!r}")
        if not (math.isfinite(self.speed_reference) and self.speed_reference > 0):
            raise ConfigError(f"CandidateConfig.speed_reference must be a positive finite number, got {self.speed_reference!r}")
        lo, hi = self.scale_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ConfigError(f"CandidateConfig.scale_range must be (low, high) with 0 < low <= high, got {self.scale_range!r}")
        if not (math.isfinite(self.min_speed) and self.min_speed >= 0):
            raise ConfigError(f"CandidateConfig.min_speed must be a finite number >= 0, got {self.min_speed!r}")
        if not isinstance(self.seed, int):
            raise ConfigError(f"CandidateConfig.seed must be an integer, got {self.seed!r}")

    def scale(self, current_speed: float) -> float:
        """The world's scale s for a person now walking at `current_speed` (m/s): s * speed = speed_reference,
        clipped to scale_range (a person standing still gets the largest scale)."""
        lo, hi = self.scale_range
        u = float(current_speed)
        return hi if u <= 0 else float(np.clip(self.speed_reference / u, lo, hi))


@dataclass
class CandidateSet:
    """S human samples with their K refined candidates: everything the selectors and the HLP need."""

    observation: dict[str, np.ndarray]
    """the `Observation` fields stacked over samples, scaled world: points (S, N_pts, 2), points_mask, ..."""
    future: np.ndarray
    """(S, N, 2) float32 what the person did at the basis times, ego frame, scaled world"""
    speed: np.ndarray
    """(S,) the person's mean speed over the horizon, m/s (real world)"""
    scale: np.ndarray
    """(S,) the sample's world scale s: observation, future and candidates are stored scaled by it"""
    candidates: np.ndarray
    """(S, K, 2, n+1) float32 refined candidates, ego frame, metres"""
    residual: np.ndarray
    """(S, K) float32 projection residuals (the optimizer cost)"""
    ped_id: np.ndarray
    """(S,) pedestrian id in its file"""
    frame: np.ndarray
    """(S,) frame of the sample's present"""
    source: np.ndarray
    """(S,) str file stem"""
    scene: np.ndarray
    """(S,) str recording location (`crowdfm.data.human.scene_name`)"""
    free: np.ndarray | None = None
    """(S, K) bool the collision-free candidates (`cost_and_free`; `choosable` applies the planners' rule to
    them); not cached: None until set"""

    def __len__(self) -> int:
        return len(self.future)

    def subset(self, idx: np.ndarray) -> "CandidateSet":
        """The samples `idx` (indices or a boolean mask)."""
        return CandidateSet({k: v[idx] for k, v in self.observation.items()}, **{k: getattr(self, k)[idx] for k in _ROW_KEYS},
                            free=None if self.free is None else self.free[idx])

    @classmethod
    def concat(cls, sets: list["CandidateSet"]) -> "CandidateSet":
        if not sets:
            raise DataError("no human samples to concatenate")
        obs = {k: np.concatenate([s.observation[k] for s in sets]) for k in OBS_KEYS}
        free = None if any(s.free is None for s in sets) else np.concatenate([s.free for s in sets])
        return cls(obs, **{k: np.concatenate([getattr(s, k) for s in sets]) for k in _ROW_KEYS}, free=free)

    def mirrored(self) -> "CandidateSet":
        """The same samples reflected across each ego x axis (y -> -y): observation, future and candidates."""
        obs = {k: v * MIRROR_SIGNS[k] if k in MIRROR_SIGNS else v for k, v in self.observation.items()}
        rows = {k: getattr(self, k) for k in _ROW_KEYS}
        rows["future"] = self.future * np.array([1, -1], np.float32)  # (S, N, 2)
        rows["candidates"] = self.candidates * np.array([1, -1], np.float32)[:, None]  # (S, K, 2, n+1)
        return CandidateSet(obs, **rows, free=self.free)  # a reflection keeps every clearance

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat dict for npz storage (observation fields prefixed `obs_`)."""
        return {**{f"obs_{k}": v for k, v in self.observation.items()}, **{k: getattr(self, k) for k in _ROW_KEYS}}

    @classmethod
    def from_arrays(cls, arrays) -> "CandidateSet":
        return cls({k: arrays[f"obs_{k}"] for k in OBS_KEYS}, **{k: arrays[k] for k in _ROW_KEYS})

    def inputs(self, idx: np.ndarray | slice = slice(None)) -> dict[str, torch.Tensor]:
        """The model input batch of the samples `idx`."""
        return inputs_from_dict({k: v[idx] for k, v in self.observation.items()})

    def observation_at(self, i: int) -> Observation:
        return Observation.from_dict({k: v[i] for k, v in self.observation.items()})


def flow_fingerprint(directory: str | os.PathLike) -> str:
    """A short hash of a flow checkpoint's weights and config (keys the candidate cache)."""
    digest = hashlib.sha256()
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        digest.update((Path(directory) / name).read_bytes())
    return digest.hexdigest()[:16]


def load_flow(flow: str | None) -> tuple[FlowModel, str]:
    """The frozen flow model (eval mode) of folder `flow` (None: the shipped one) and its fingerprint."""
    directory = Path(flow) if flow else WEIGHTS_DIR / "flow"
    if not (directory / WEIGHTS_FILE).exists():
        raise CheckpointError(f"no flow weights in {directory}" + ("" if flow else " (the package ships none yet); pass --flow DIR"))
    model = load_model(directory).eval().requires_grad_(False)
    return model, flow_fingerprint(directory)


def _cache_key(path: Path, fingerprint: str, config: CandidateConfig) -> str:
    human = {f.name: getattr(HUMAN, f.name) for f in fields(HUMAN) if f.name != "basis"}
    basis = {"order": HUMAN.basis.order, "horizon": HUMAN.basis.horizon, "num_samples": HUMAN.basis.num_samples}
    spec = {"version": CACHE_VERSION, "flow": fingerprint, "file": file_sha256(path),
            "candidates": asdict(config), "human": human, "basis": basis}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def candidate_planner(flow: FlowModel, config: CandidateConfig) -> CrowdFMPlanner:
    """The `crowdfm` pipeline (flow, guidance, projection) that makes the candidates of `config`."""
    planner_config = CrowdFMConfig(num_samples=config.num_candidates, steps=config.flow_steps,
                                   guidance=config.guidance, projection=config.projection, selector="cost")
    return CrowdFMPlanner(planner_config, model=flow)


def _sample_generator(config: CandidateConfig, stem: str, index: int) -> torch.Generator:
    seed = np.random.SeedSequence([config.seed, zlib.crc32(stem.encode()), index]).generate_state(2, np.uint32)
    return torch.Generator().manual_seed(int(seed[0]) << 32 | int(seed[1]))


def _chunk(flow: FlowModel, samples: list, first: int, stem: str, config: CandidateConfig) -> CandidateSet:
    """CandidateSet (scaled worlds) of consecutive human samples whose first has index `first` in its file."""
    scales = [config.scale(np.linalg.norm(s.observation.velocity)) for s in samples]
    observations = [s.observation.scaled(k) for s, k in zip(samples, scales)]
    planner = candidate_planner(flow, config)
    made = [[t.numpy() for t in planner.candidates(obs.sanitized(), _sample_generator(config, stem, first + i))[:2]]
            for i, obs in enumerate(observations)]
    return CandidateSet(
        observation={k: np.stack([getattr(o, k) for o in observations]) for k in OBS_KEYS},
        future=np.stack([s.future * k for s, k in zip(samples, scales)]).astype(np.float32),
        speed=np.array([s.speed for s in samples], np.float32),
        scale=np.array(scales, np.float32),
        candidates=np.stack([m[0] for m in made]).astype(np.float32),
        residual=np.stack([m[1] for m in made]).astype(np.float32),
        ped_id=np.array([s.ped_id for s in samples], np.int64),
        frame=np.array([s.frame for s in samples], np.int64),
        source=np.array([s.source for s in samples]),
        scene=np.array([s.scene for s in samples]),
    )


def generate_candidates(path: str | os.PathLike, flow: FlowModel, fingerprint: str, config: CandidateConfig,
                        cache: str | os.PathLike, progress: bool = True) -> CandidateSet | None:
    """The candidates of one human file, generated into the cache (or resumed, or read back); None when the
    file has no sample at this stride and minimum speed."""
    path = Path(path)
    folder = Path(cache) / f"{path.stem}-{_cache_key(path, fingerprint, config)}"
    done = folder / "complete.json"
    if not done.exists():
        total = sum(1 for _ in human_samples(path, config.stride, config.min_speed, replace(HUMAN, scan=False)))
        chunks = 0
        while (folder / f"chunk_{chunks:05d}.npz").exists():
            chunks += 1
        # the samples of finished chunks are skipped (they still pay their LiDAR scan, ~1 ms each)
        samples = itertools.islice(human_samples(path, config.stride, config.min_speed, HUMAN), chunks * CHUNK, None)
        bar = tqdm(total=total, initial=min(total, chunks * CHUNK), disable=not progress, dynamic_ncols=True,
                   desc=f"candidates {path.stem}")
        for c in itertools.count(chunks):
            batch = list(itertools.islice(samples, CHUNK))
            if not batch:
                break
            arrays = _chunk(flow, batch, c * CHUNK, path.stem, config).arrays()
            atomic_write(folder / f"chunk_{c:05d}.npz", lambda p: _savez(p, arrays))
            bar.update(len(batch))
        bar.close()
        atomic_write(done, lambda p: p.write_text(json.dumps({"samples": total, "file": str(path)}) + "\n"))
    total = json.loads(done.read_text())["samples"]
    parts = []
    for i in range(math.ceil(total / CHUNK)):
        chunk = folder / f"chunk_{i:05d}.npz"
        try:
            with np.load(chunk) as arrays:
                parts.append(CandidateSet.from_arrays(arrays))
        except (OSError, ValueError, KeyError) as e:
            raise DataError(f"{chunk}: unreadable candidate cache chunk ({e}); delete {folder} to regenerate it") from None
    return CandidateSet.concat(parts) if parts else None


def _savez(path: Path, arrays: dict) -> None:
    with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to the temporary name
        np.savez(f, **arrays)


def load_candidates(human: tuple[str, ...], flow: FlowModel, fingerprint: str, config: CandidateConfig,
                    cache: str | os.PathLike, progress: bool = True) -> CandidateSet:
    """The candidates of every file in `human`, in order (files without samples are left out)."""
    if not human:
        raise ConfigError("human must name at least one ETH/UCY trajectory file")
    sets = [s for p in human if (s := generate_candidates(p, flow, fingerprint, config, cache, progress)) is not None]
    if not sets:
        raise DataError(f"no human samples in {list(human)} at stride {config.stride} and min_speed {config.min_speed}")
    return CandidateSet.concat(sets)


def cost_and_free(cands: CandidateSet, cost: CostFunction) -> tuple[np.ndarray, np.ndarray]:
    """The cost function J (S, K) of every candidate and whether it is collision-free (S, K), exactly as a
    planner selecting with `cost` sees them (every point and pedestrian of the observation)."""
    J, free = np.zeros(cands.residual.shape), np.zeros(cands.residual.shape, bool)
    for i in range(len(cands)):
        scene = cost.scene(cands.observation_at(i).sanitized())
        xi = torch.as_tensor(cands.candidates[i])
        J[i] = cost.score(xi, torch.as_tensor(cands.residual[i]), scene).numpy()
        free[i] = cost.collision_free(xi, scene)[0].numpy()
    return J, free


def choosable(free: np.ndarray) -> np.ndarray:
    """What the planners' rule chooses among: the collision-free candidates, or all of them when none is.
    free (S, K) bool -> (S, K) bool."""
    return free | ~free.any(axis=1, keepdims=True)


def split_by_person(cands: CandidateSet, val_fraction: float) -> tuple[CandidateSet, CandidateSet | None]:
    """(train, val): a person (file, pedestrian id) is in val when a hash of them falls below val_fraction."""
    bucket = np.array([zlib.crc32(f"{s}:{p}".encode()) % 10000 for s, p in zip(cands.source, cands.ped_id)])
    val = bucket < round(val_fraction * 10000)
    return cands.subset(~val), (cands.subset(val) if val.any() else None)


# ---------------------------------------------------------------------------------------------- training
@dataclass
class TrainScorerConfig:
    """Optimisation settings of `fit_scorer`."""

    steps: int = 3000
    """total optimisation steps"""
    batch_size: int = 32
    """samples (each with its K candidates) per step, drawn with replacement"""
    lr: float = 3e-4
    """peak AdamW learning rate"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    warmup: int = 100
    """linear learning-rate warm-up steps before the cosine decay"""
    grad_clip: float = 1.0
    """clip the gradient norm to this value"""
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
    progress: bool = True
    """show a tqdm progress bar"""
    model: ScorerConfig = field(default_factory=ScorerConfig)
    """the scorer to train"""

    def __post_init__(self):
        for name in ("steps", "batch_size", "val_every", "ckpt_every", "eval_batch"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.warmup, int) and self.warmup >= 0):
            raise ConfigError(f"warmup must be an integer >= 0, got {self.warmup!r}")
        for name in ("lr", "grad_clip"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("weight_decay", "lam", "label_temperature"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")


@dataclass
class TrainScorerResult:
    scorer: Scorer
    """the trained scorer, in eval mode"""
    history: dict
    """{"train": [loss per step], "val": [{"step", "loss", "accuracy", "hlp", "best_of_k"}, ...]}"""
    out: Path
    """the output folder"""


def _batch(cands: CandidateSet, idx, choose_free: bool = False) -> tuple[dict, torch.Tensor, torch.Tensor,
                                                                         torch.Tensor, torch.Tensor | None]:
    """inputs, candidates (B, K, 2, n+1), residual (B, K), future (B, N, 2) of the samples idx, and the mask
    (B, K) of the candidates the loss chooses among (None: all)."""
    mask = torch.as_tensor(choosable(cands.free[idx])) if choose_free else None
    return (cands.inputs(idx), torch.as_tensor(cands.candidates[idx]), torch.as_tensor(cands.residual[idx]),
            torch.as_tensor(cands.future[idx]), mask)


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
        inputs, xi, residual, future, mask = _batch(cands, idx, choose_free)
        logits = scorer(inputs, xi)  # (B, K)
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
               flow: FlowModel | None = None, resume: bool = True, meta: dict | None = None) -> TrainScorerResult:
    """Train on `train`, validate on `val` (None: no validation), checkpoint into `out` (meta goes into the
    scorer's config.json)."""
    out = Path(out)
    if len(train) == 0:
        raise DataError("the scorer's training split is empty")
    training = {k: v for k, v in asdict(config).items() if k not in ("model", "progress")}
    meta = {**(meta or {}), "training": training}  # the settings that made it, beside the architecture
    if config.choose_free and (train.free is None or (val is not None and val.free is None)):
        raise ConfigError("choose_free needs the candidate sets' `free` masks (set them from `cost_and_free`)")
    if config.mirror:
        train = CandidateSet.concat([train, train.mirrored()])
    with torch.random.fork_rng(devices=[]):  # seeded weights and dropout; the global RNG state is left alone
        torch.manual_seed(config.seed)
        scorer = _init_scorer(config, train, flow)
        scorer.encoder.requires_grad_(not config.freeze_encoder)
        rng = np.random.default_rng(config.seed)
        trained = [p for p in scorer.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(trained, lr=config.lr, weight_decay=config.weight_decay, foreach=True)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: _lr_factor(s, config))
        history: dict = {"train": [], "val": []}
        step = 0
        state = load_training_state(out) if resume else None
        if state is not None:
            check_config(config.model, ScorerConfig(**state["model_config"]))
            scorer.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            schedule.load_state_dict(state["schedule"])
            rng.bit_generator.state = state["rng"]
            torch.set_rng_state(state["torch_rng"])
            history, step = state["history"], state["step"]

        def checkpoint() -> None:
            save_training_state(out, {
                "model_config": asdict(config.model), "model": scorer.state_dict(), "optimizer": optimizer.state_dict(),
                "schedule": schedule.state_dict(), "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "history": history, "step": step,
            })
            save_scorer(scorer, out, meta)
            atomic_write(out / "history.json", lambda p: p.write_text(json.dumps(history)))
            plot_history(history, out / "curves.png")

        bar = tqdm(total=config.steps, initial=step, disable=not config.progress, desc="train-scorer", dynamic_ncols=True)
        while step < config.steps:
            scorer.train()
            inputs, xi, residual, future, mask = _batch(train, rng.integers(0, len(train), config.batch_size),
                                                        config.choose_free)
            loss = _loss(scorer(inputs, xi), DEFAULT_BASIS.positions_torch(xi), residual, future, mask, config.lam,
                         config.label_temperature)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(trained, config.grad_clip)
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


def _lr_factor(step: int, config: TrainScorerConfig) -> float:
    if step < config.warmup:
        return (step + 1) / config.warmup
    progress = (step - config.warmup) / max(1, config.steps - config.warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def plot_history(history: dict, path: Path) -> None:
    """Loss (train smoothed, val), validation accuracy and validation HLP (with the best-of-K floor), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    train = np.asarray(history["train"])
    steps = np.arange(1, len(train) + 1)
    window = max(1, len(train) // 50)
    axes[0].plot(steps, train, color="tab:blue", alpha=0.25, lw=0.8)
    axes[0].plot(steps[window - 1:], np.convolve(train, np.ones(window) / window, mode="valid"), color="tab:blue", label="train")
    val = history["val"]
    if val:
        at = [v["step"] for v in val]
        axes[0].plot(at, [v["loss"] for v in val], "o-", color="tab:orange", label="val")
        axes[1].plot(at, [v["accuracy"] for v in val], "o-", color="tab:orange")
        axes[2].plot(at, [v["hlp"] for v in val], "o-", color="tab:orange", label="scorer's top choice")
        axes[2].plot(at, [v["best_of_k"] for v in val], "--", color="black", label="best of K (floor)")
        axes[2].legend()
    axes[0].set(xlabel="step", ylabel="loss", title="scorer loss")
    axes[0].legend()
    axes[1].set(xlabel="step", ylabel="accuracy", title="val: top logit = closest candidate")
    axes[2].set(xlabel="step", ylabel="HLP (m)", title="val: human-likeness")
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- entry point
def train_scorer(
    human: tuple[str, ...],
    out: str,
    flow: str | None = None,
    cache: str | None = None,
    steps: int = 3000,
    batch_size: int = 32,
    lr: float = 3e-4,
    weight_decay: float = 1e-4,
    warmup: int = 100,
    lam: float = 0.1,
    label_temperature: float = 0.1,
    mirror: bool = False,
    choose_free: bool = False,
    num_candidates: int = 64,
    stride: int = 5,
    min_speed: float = 0.2,
    speed_reference: float = 1.0,
    exclude_scene: str | None = None,
    val_fraction: float = 0.1,
    val_every: int = 250,
    ckpt_every: int = 500,
    init_from_flow: bool = True,
    freeze_encoder: bool = False,
    seed: int = 0,
    resume: bool = True,
    progress: bool = True,
    model: ScorerConfig = ScorerConfig(),
) -> TrainScorerResult:
    """Train the learned scorer on human trajectories and export it to `out`.

    Args:
        human: ETH/UCY trajectory files (tab-separated frame, id, x, y).
        out: output folder (model.safetensors, config.json, training_state.pt, history.json, curves.png).
        flow: flow checkpoint folder that makes the candidates (default: the shipped one).
        cache: candidate cache folder (default: OUT/cache); reused by any run with the same flow and settings.
        steps: total optimisation steps.
        batch_size: samples (each with K candidates) per step.
        lr: peak AdamW learning rate.
        weight_decay: AdamW weight decay.
        warmup: linear learning-rate warm-up steps.
        lam: weight of the softmax-weighted optimizer cost in the loss.
        label_temperature: 0: hard labels (the closest candidate); > 0: soft targets softmax(-distance / this).
        mirror: also train on every sample's mirror image (y -> -y).
        choose_free: learn the planners' choice: among the collision-free candidates, label the closest of those.
        num_candidates: K, candidates per sample.
        stride: keep every stride-th frame step of each file.
        min_speed: leave out people slower than this over the horizon (m/s).
        speed_reference: each sample is made in a world scaled so that the person walks at this speed (m/s).
        exclude_scene: leave out the files of this scene (eth, hotel, zara, univ), e.g. to test on it.
        val_fraction: fraction of the people held out for validation.
        val_every: steps between validations.
        ckpt_every: steps between checkpoints.
        init_from_flow: start the context encoder and normaliser from the flow model's.
        freeze_encoder: keep that context encoder fixed; train only the scorer's own layers.
        seed: seed of the candidates' noise, the initial weights and the data order.
        resume: continue from OUT/training_state.pt when it exists.
        progress: show progress bars.
        model: the scorer architecture.
    """
    if not (math.isfinite(val_fraction) and 0 <= val_fraction < 1):
        raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    files = tuple(p for p in human if exclude_scene is None or scene_name(p) != exclude_scene)
    if not files:
        raise ConfigError(f"exclude_scene={exclude_scene!r} leaves none of the human files {list(human)}")
    config = TrainScorerConfig(steps=steps, batch_size=batch_size, lr=lr, weight_decay=weight_decay, warmup=warmup,
                               lam=lam, label_temperature=label_temperature, mirror=mirror, choose_free=choose_free,
                               freeze_encoder=freeze_encoder, val_every=val_every, ckpt_every=ckpt_every,
                               init_from_flow=init_from_flow,
                               seed=seed, progress=progress, model=copy.deepcopy(model))
    candidates = CandidateConfig(num_candidates=num_candidates, stride=stride, min_speed=min_speed,
                                 speed_reference=speed_reference, seed=seed)
    flow_model, fingerprint = load_flow(flow)
    cands = load_candidates(files, flow_model, fingerprint, candidates, cache or Path(out) / "cache", progress)
    if choose_free:
        cands.free = cost_and_free(cands, CrowdFMConfig().cost_function())[1]
    train, val = split_by_person(cands, val_fraction)
    meta = {"flow": fingerprint, "flow_dir": str(flow or WEIGHTS_DIR / "flow"), "files": [Path(p).stem for p in files],
            "scenes": sorted(set(cands.scene.tolist())), "samples": len(cands), "candidates": asdict(candidates)}
    return fit_scorer(train, val, out, config, flow_model, resume=resume, meta=meta)
