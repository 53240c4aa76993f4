"""Human candidate sets: ETH/UCY samples with the K candidates the `crowdfm` planner makes for them, cached.

    flow, fingerprint = load_flow("runs/flow")                                        # None: the shipped flow
    cands = load_candidates(files, flow, fingerprint, CandidateConfig(), "runs/scorer/cache")
    J, cands.free = cost_and_free(cands, config.planner.cost_function())              # as the planner sees them
    train, val = cands.split_by_person(0.1)

What the scorer learns from (`crowdfm.train.scorer`) and what the HLP benchmark (`crowdfm.eval.hlp`) selects from.

Candidates. Every ETH/UCY sample (`crowdfm.data.human`, every `stride`-th frame step, people slower than
`min_speed` over the horizon left out) gets K candidates made by the `crowdfm` planner of `CandidateConfig.planner`
itself (`CrowdFMPlanner.candidates`): the frozen flow model encodes the person's observation, draws K
trajectories with collision guidance, and the PRIEST projection refines them (which also gives each one's
residual, the "optimizer cost"). The same configuration's cost function is what the HLP "cost" column and
`choose_free` select with. They are generated once and cached under `cache/<file>-<key>/` in chunks of `CHUNK`
samples (npz, each written atomically, so a killed run resumes at the last finished chunk); the key hashes the
flow checkpoint's files, the human file's bytes and every setting that changes the candidates (not the cost
weights, the selector or the scorer), so a new flow or setting never reuses stale candidates. Each sample's noise
comes from its own generator seeded by (the planner's seed, file, sample index): the candidates do not depend on
chunking or on which other files are loaded.

Human speed. People walk faster (~1.3 m/s, up to ~2.5 m/s in ETH) than the robot (the expert data cruise at
`CostConfig.desired_speed` = 1 m/s, v_max = 1 m/s), and some walk slower. Each sample is therefore made in a
world scaled by s = clip(speed_reference / u, *scale_range), u being the person's *current* speed (what a
planner could know; the future is never used): there the person walks at the robot's speed, and the whole
`crowdfm` pipeline runs unchanged in it: the flow, its guidance, the projection with the robot's bounds, and
later the cost function and the scorer. This is a planner configured at the person's speed (every length of
the robot's configuration scaled by 1/s) with the flow seeing the robot-speed world it was trained on. The
cache stores the scaled world (observation, future, candidates) and s; HLP distances are reported in metres of
the real world (scaled distance / s). Every selector (scorer, cost function, the best-of-K floor) picks from the
very same cached candidate sets, so the comparison between them is fair.
"""

from __future__ import annotations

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
from tqdm import tqdm

from crowdfm.data.human import PAST_TIMES, HumanConfig, human_samples, sample_history
from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.io import atomic_write, file_sha256
from crowdfm.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, load_model
from crowdfm.models.flow import FlowModel
from crowdfm.models.inputs import inputs_from_dict
from crowdfm.observation import MIRROR_SIGNS, Observation
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.crowdfm_planner import KEEP_GOING_MIN_SPEED, CrowdFMConfig, CrowdFMPlanner
from crowdfm.planning.selection import CostFunction

CHUNK = 128
"""samples per cache file"""
CACHE_VERSION = 3
"""bumped when the cache layout or the generation procedure changes (3: the settings are a CrowdFMConfig's)"""
HUMAN = HumanConfig()
"""how human samples are made (the data module's defaults)"""
OBS_KEYS = tuple(f.name for f in fields(Observation))
HISTORY_KEYS = ("past", "past_mask", "peds_past", "peds_past_mask")
"""`CandidateSet.history`'s arrays: (S, H, 2), (S, H), (S, M, H, 2), (S, M, H) at `crowdfm.data.human.PAST_TIMES`"""
_ROW_KEYS = ("future", "speed", "scale", "candidates", "residual", "ped_id", "frame", "source", "scene")
NOT_CANDIDATES = ("checkpoint", "selector", "scorer_checkpoint", "cost", "freeze")
"""the planner settings that do not change the candidates (left out of the cache key; `freeze` changes them by
float rounding at most)"""
KEYED_IF_CHANGED = {"solver": "euler", "schedule": "uniform", "keep_going": False}
"""planner settings added after caches were made: in the key only when not at these defaults, so that the keys
of existing caches (made with the defaults) stay valid"""


# ---------------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class CandidateConfig:
    """How the K candidates of a human sample are made (the same candidates for every selector)."""

    planner: CrowdFMConfig = field(default_factory=CrowdFMConfig)
    """the `crowdfm` planner (default: `CrowdFMConfig()`, whose safety model is `SafetyModel()`: the one the shipped
    scorer was trained and measured with, not `crowdfm_planner.CROWDFM_SAFETY`) whose pipeline makes the candidates (num_samples = K,
    steps, guidance, project, projection, safety, robot; seed: of every sample's noise) and whose cost function
    the HLP "cost" column and choose_free select with (cost, safety, robot); its flow is --flow (checkpoint must
    stay None), its selector and scorer_checkpoint are not read"""
    speed_reference: float = 1.0
    """the speed the person walks at in the scaled world, m/s: the robot's cruising speed"""
    scale_range: tuple[float, float] = (0.4, 2.0)
    """bounds of the scale s = speed_reference / current speed (people at 0.5 .. 2.5 m/s are matched exactly)"""
    stride: int = 5
    """keep every stride-th frame step of each file (consecutive samples overlap by 12 of 13 future frames)"""
    min_speed: float = 0.2
    """leave out samples whose mean speed over the horizon is below this, m/s (people standing)"""

    def __post_init__(self):
        if not isinstance(self.planner, CrowdFMConfig):
            raise ConfigError(f"CandidateConfig.planner must be a CrowdFMConfig, got {self.planner!r}")
        if self.planner.checkpoint is not None:
            raise ConfigError(f"CandidateConfig.planner.checkpoint is not read (the flow is --flow), got "
                              f"{self.planner.checkpoint!r}")
        if isinstance(self.stride, bool) or not (isinstance(self.stride, int) and self.stride >= 1):
            raise ConfigError(f"CandidateConfig.stride must be an integer >= 1, got {self.stride!r}")
        if not (math.isfinite(self.speed_reference) and self.speed_reference > 0):
            raise ConfigError(f"CandidateConfig.speed_reference must be a positive finite number, got {self.speed_reference!r}")
        lo, hi = self.scale_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ConfigError(f"CandidateConfig.scale_range must be (low, high) with 0 < low <= high, got {self.scale_range!r}")
        if not (math.isfinite(self.min_speed) and self.min_speed >= 0):
            raise ConfigError(f"CandidateConfig.min_speed must be a finite number >= 0, got {self.min_speed!r}")

    def scale(self, current_speed: float) -> float:
        """The world's scale s for a person now walking at `current_speed` (m/s): s * speed = speed_reference,
        clipped to scale_range (a person standing still gets the largest scale)."""
        lo, hi = self.scale_range
        u = float(current_speed)
        return hi if u <= 0 else float(np.clip(self.speed_reference / u, lo, hi))

    def key_settings(self) -> dict:
        """Every setting that changes the candidates (what the cache key hashes)."""
        settings = asdict(self)
        settings["planner"] = {k: v for k, v in settings["planner"].items() if k not in NOT_CANDIDATES
                               and not (k in KEYED_IF_CHANGED and v == KEYED_IF_CHANGED[k])}
        if self.planner.keep_going:  # the speed below which it adds no candidate changes the candidates too
            settings["planner"]["keep_going_min_speed"] = KEEP_GOING_MIN_SPEED
        return settings


# ---------------------------------------------------------------------------------------------- the set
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
    """(S, K) bool the collision-free candidates (`cost_and_free`; `crowdfm.planning.selection.choosable` applies
    the planners' rule to them); not cached: None until set"""
    history: dict[str, np.ndarray] | None = None
    """the recent past (`HISTORY_KEYS`: the person's own path and their neighbours', scaled world, ego frame; see
    `crowdfm.data.human.sample_history`); not cached: None until `attach_history`"""

    def __len__(self) -> int:
        return len(self.future)

    def subset(self, idx: np.ndarray) -> "CandidateSet":
        """The samples `idx` (indices or a boolean mask)."""
        return CandidateSet({k: v[idx] for k, v in self.observation.items()}, **{k: getattr(self, k)[idx] for k in _ROW_KEYS},
                            free=None if self.free is None else self.free[idx],
                            history=None if self.history is None else {k: v[idx] for k, v in self.history.items()})

    @classmethod
    def concat(cls, sets: list["CandidateSet"]) -> "CandidateSet":
        if not sets:
            raise DataError("no human samples to concatenate")
        obs = {k: np.concatenate([s.observation[k] for s in sets]) for k in OBS_KEYS}
        free = None if any(s.free is None for s in sets) else np.concatenate([s.free for s in sets])
        history = (None if any(s.history is None for s in sets) else
                   {k: np.concatenate([s.history[k] for s in sets]) for k in HISTORY_KEYS})
        return cls(obs, **{k: np.concatenate([getattr(s, k) for s in sets]) for k in _ROW_KEYS}, free=free,
                   history=history)

    def mirrored(self) -> "CandidateSet":
        """The same samples reflected across each ego x axis (y -> -y): observation, future and candidates."""
        obs = {k: v * MIRROR_SIGNS[k] if k in MIRROR_SIGNS else v for k, v in self.observation.items()}
        rows = {k: getattr(self, k) for k in _ROW_KEYS}
        rows["future"] = self.future * np.array([1, -1], np.float32)  # (S, N, 2)
        rows["candidates"] = self.candidates * np.array([1, -1], np.float32)[:, None]  # (S, K, 2, n+1)
        history = None if self.history is None else {
            k: v * np.array([1, -1], np.float32) if k in ("past", "peds_past") else v for k, v in self.history.items()}
        return CandidateSet(obs, **rows, free=self.free, history=history)  # a reflection keeps every clearance

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat dict for npz storage (observation fields prefixed `obs_`)."""
        return {**{f"obs_{k}": v for k, v in self.observation.items()}, **{k: getattr(self, k) for k in _ROW_KEYS}}

    @classmethod
    def from_arrays(cls, arrays) -> "CandidateSet":
        return cls({k: arrays[f"obs_{k}"] for k in OBS_KEYS}, **{k: arrays[k] for k in _ROW_KEYS})

    def inputs(self, idx: np.ndarray | slice = slice(None)) -> dict[str, torch.Tensor]:
        """The model input batch of the samples `idx`."""
        return inputs_from_dict({k: v[idx] for k, v in self.observation.items()})

    def history_batch(self, idx: np.ndarray | slice = slice(None)) -> dict[str, torch.Tensor] | None:
        """The scorer's history batch (`crowdfm.models.scorer.HISTORY_SHAPES`) of the samples `idx`; None when no
        history is attached."""
        if self.history is None:
            return None
        return {k: torch.as_tensor(v[idx]) for k, v in self.history.items()}

    def observation_at(self, i: int) -> Observation:
        return Observation.from_dict({k: v[i] for k, v in self.observation.items()})

    def split_by_person(self, val_fraction: float) -> tuple["CandidateSet", "CandidateSet | None"]:
        """(train, val): a person (file, pedestrian id) is in val when a hash of them falls below val_fraction,
        so the overlapping windows of one walk never sit on both sides; val is None when it is empty."""
        if not (math.isfinite(val_fraction) and 0 <= val_fraction < 1):
            raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
        bucket = np.array([zlib.crc32(f"{s}:{p}".encode()) % 10000 for s, p in zip(self.source, self.ped_id)])
        val = bucket < round(val_fraction * 10000)
        return self.subset(~val), (self.subset(val) if val.any() else None)


# ---------------------------------------------------------------------------------------------- generation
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
            "candidates": config.key_settings(), "human": human, "basis": basis}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def candidate_planner(flow: FlowModel, config: CandidateConfig) -> CrowdFMPlanner:
    """The `crowdfm` planner of `config` (flow, guidance, projection) that makes its candidates."""
    return CrowdFMPlanner(replace(config.planner, selector="cost"), model=flow)  # no scorer to load


def _sample_generator(config: CandidateConfig, stem: str, index: int) -> torch.Generator:
    seed = np.random.SeedSequence([config.planner.seed, zlib.crc32(stem.encode()), index]).generate_state(2, np.uint32)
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


def attach_history(cands: CandidateSet, human: tuple[str, ...], config: CandidateConfig,
                   times: tuple[float, ...] = PAST_TIMES) -> CandidateSet:
    """Set `cands.history` from the tracks of the files `human` (those `cands` was made from, with `config`'s
    stride and minimum speed): every sample's past `times` seconds ago (`crowdfm.data.human.sample_history`),
    in its scaled world.
    Read from the files, not cached (cheap next to the candidates); raises DataError when a sample has no match."""
    by_key = {}
    for path in human:
        h = sample_history(path, config.stride, config.min_speed, replace(HUMAN, scan=False), tuple(times))
        for i, key in enumerate(zip(h["ped_id"].tolist(), h["frame"].tolist())):
            by_key[(Path(path).stem, *key)] = (h, i)
    rows = []
    for source, pid, frame in zip(cands.source.tolist(), cands.ped_id.tolist(), cands.frame.tolist()):
        if (source, pid, frame) not in by_key:
            raise DataError(f"no history for sample (file {source}, pedestrian {pid}, frame {frame}) in {list(human)}")
        rows.append(by_key[(source, pid, frame)])
    scale = cands.scale.astype(np.float32)
    history = {}
    for k in HISTORY_KEYS:
        stacked = np.stack([h[k][i] for h, i in rows]) if rows else np.zeros((0,))
        lengths = k in ("past", "peds_past")
        history[k] = (stacked * scale.reshape(-1, *[1] * (stacked.ndim - 1))).astype(np.float32) if lengths else stacked
    cands.history = history
    return cands


# ---------------------------------------------------------------------------------------------- selection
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
