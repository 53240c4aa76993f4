"""`crowdfm generate-data`: the expert dataset from closed-loop rollouts labelled by the CEM expert.

Work items: item i (i = 0, 1, 2, ...) is one episode, fully determined by (global seed, i): its world family is
``worlds[i % len(worlds)]`` and everything else (layout, crowd size, start/goal, episode seed, executor) is drawn
from ``numpy.random.default_rng([seed, i])``. Episode seeds are >= 10**6, away from the benchmark's small seeds.

Episode: every `label_every`-th control step the expert labels the state: ``CEMPlanner.expert_modes`` gives the
best distinct collision-free trajectories (ego frame) with their costs and residuals; a state with none is not
saved. The executed action comes from the episode's executor:
- ``expert``: the best expert mode, re-planned at every label step and followed in between (the plan is carried
  in the world frame, time-shifted and re-expressed in the current ego frame);
- ``noisy``: the same with Ornstein-Uhlenbeck noise on (v, omega), so the data visits states off the expert's path;
- any other registered planner (``dwa``, ``goal``, ``crowdfm``): that planner drives, the expert only labels; with
  ``crowdfm`` this is a DAgger round: the learned planner visits the states it really visits, the expert labels them.
With ``expert_future`` > 0 the expert plans against the crowd's actual next seconds (``sim/foresight.py``: the
crowd rolled forward on a copy, each pedestrian given the constant velocity that best fits its real path) instead
of the tracker's present velocities; the saved observation is still the one the student sees.
The episode ends on an outcome (success, collision, timeout) or after `max_steps` control steps.

Shards: consecutive blocks of `episodes_per_shard` items, written in item order (workers run items in parallel;
results are collected in order). Generation stops after the first shard at which the dataset holds at least
`samples` samples, so the count overshoots by less than one shard. The manifest records the configuration and
the next item: a killed job loses only the shard in progress, and running the same command again resumes and
gives exactly the samples of an uninterrupted run; a larger `samples` appends.
"""

from __future__ import annotations

import itertools
import math
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from crowdfm.data.store import MAX_MODES, ExpertSample, ShardStore, make_schema, stack_samples
from crowdfm.errors import ConfigError, DataError, ScenarioError
from crowdfm.io import ensure_output_dir
from crowdfm.parallel import InProcessExecutor, PoolExecutor, RayExecutor
from crowdfm.planning.base import Plan, available_planners, make_planner
from crowdfm.planning.cem import CEMConfig, CEMPlanner
from crowdfm.planning.controller import Controller
from crowdfm.sim.foresight import foresight_observation
from crowdfm.threads import DEFAULT_TORCH_THREADS, check_threads
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

EPISODE_SEED_BASE = 10**6
"""episode seeds are drawn from [EPISODE_SEED_BASE, 2**31): the benchmark runs seeds 0, 1, 2, ..."""

# world family -> (scenario name or generator, pedestrian counts to draw from; None = the file's own count).
# Cumberland and Freiburg avoid the benchmark's 25 / 35 / 45; the Lobby files used are the 5 / 15 / 25 ones.
FAMILIES: dict[str, tuple[str, tuple[int | None, ...]]] = {
    "barn": ("barn", (0, 2, 4, 6, 9)),
    "procedural": ("procedural", (0, 5, 10, 20, 30, 40)),
    "social_contexts": ("social_contexts", (0, 10, 20, None, 45, 60)),
    "lobby_5": ("eng_hall_5", (None,)),
    "lobby_15": ("eng_hall_15", (None,)),
    "lobby_25": ("eng_hall_25", (None,)),
    "cumberland": ("cumberland", (5, 10, 15, 20, 30, 40, 55)),
    "freiburg": ("freiburg_25", (5, 10, 15, 20, 30, 40, 55)),
    # the paper's benchmark worlds at its crowd sizes (not in the default mix: the shipped dataset predates them;
    # episode seeds >= 10**6 never meet the benchmark's seeds)
    "cumberland_35": ("cumberland_35", (35, 45)),
    "lobby_35": ("lobby_35", (None,)),
    "freiburg_35": ("freiburg_35", (35, 45)),
}
DEFAULT_WORLDS = ("barn", "procedural", "social_contexts", "lobby_5", "lobby_15", "lobby_25", "cumberland", "freiburg")
PAPER_FAMILIES = ("cumberland_35", "lobby_35", "freiburg_35")
BARN_WORLDS = 300
"""number of BARN layouts (barn_cylinder_grids.npz)"""


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines the samples (the number of workers does not)."""

    seed: int = 0
    """global seed: fixes every work item"""
    worlds: tuple[str, ...] = DEFAULT_WORLDS
    """world families, cycled over the work items (see FAMILIES)"""
    executors: tuple[str, ...] = ("expert", "noisy", "dwa", "goal")
    """who drives in an episode (drawn per episode): expert, noisy (expert + noise) or a planner name"""
    episodes_per_shard: int = 24
    """work items per shard"""
    label_every: int = 5
    """control steps between labelled states (5 = 0.5 s)"""
    max_steps: int = 300
    """control steps per episode at most (300 = 30 s)"""
    max_modes: int = MAX_MODES
    """expert trajectories kept per sample at most"""
    mode_distance: float = 0.5
    """two expert modes are distinct when their mean point distance is at least this, m"""
    expert_preset: str = "fast"
    """CEMConfig preset of the cem expert (seeded with the episode seed)"""
    noise_v: float = 0.3
    """stationary std of the noise on v for the noisy executor, m/s"""
    noise_omega: float = 0.8
    """stationary std of the noise on omega, rad/s"""
    noise_time: float = 1.0
    """correlation time of the noise, s"""
    expert_future: float = 0.0
    """seconds of the crowd's actual future the labelling expert plans against (sim/foresight.py); 0: the present
    only, like the student"""

    def __post_init__(self):
        if not self.worlds:
            raise ConfigError("worlds must name at least one world family")
        for w in self.worlds:
            if w not in FAMILIES:
                raise ConfigError(f"unknown world family {w!r} in worlds; known: {', '.join(FAMILIES)}")
        CEMConfig.preset(self.expert_preset)  # raises ConfigError naming the known presets
        if not self.executors:
            raise ConfigError("executors must name at least one executor")
        for e in self.executors:
            if e not in ("expert", "noisy") and e not in available_planners():
                raise ConfigError(f"unknown executor {e!r}; use expert, noisy or a planner: {', '.join(available_planners())}")
        for name in ("episodes_per_shard", "label_every", "max_steps", "max_modes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"GenerateConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("mode_distance", "noise_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"GenerateConfig.{name} must be positive, got {v!r}")
        for name in ("noise_v", "noise_omega", "expert_future"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"GenerateConfig.{name} must be >= 0, got {v!r}")

    def as_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


ADDED_FIELDS = {"expert_future": 0.0}
"""GenerateConfig fields added after datasets were made: a manifest without one was made with this value"""


@dataclass(frozen=True)
class WorkItem:
    """One episode to run."""

    index: int
    """position in the work order"""
    family: str
    """world family (a key of FAMILIES)"""
    agents: int | None
    """pedestrians (None: the scenario file's own count)"""
    layout: int
    """BARN layout index / procedural layout seed / start-goal choice for PEDSIM files"""
    seed: int
    """episode seed (crowd, sensors, expert)"""
    executor: str
    """who drives"""

    @property
    def world(self) -> str:
        """The world's name in the provenance of its samples."""
        crowd = "file" if self.agents is None else str(self.agents)
        return f"{self.family}-{self.layout}@{crowd}"


def work_item(config: GenerateConfig, index: int) -> WorkItem:
    """Item `index` of the work order (depends only on config.seed, config.worlds, config.executors)."""
    rng = np.random.default_rng([config.seed, index])
    family = config.worlds[index % len(config.worlds)]
    counts = FAMILIES[family][1]
    return WorkItem(
        index=index,
        family=family,
        agents=counts[int(rng.integers(len(counts)))],
        layout=int(rng.integers(BARN_WORLDS if family == "barn" else 2**31)),
        seed=int(rng.integers(EPISODE_SEED_BASE, 2**31)),
        executor=config.executors[int(rng.integers(len(config.executors)))],
    )


def candidate_scenarios(item: WorkItem):
    """The scenarios to try for a work item, best first. PEDSIM files: by `item.layout`, the paper's start/goal
    reversed, or a pair of the file's waypoints >= 8 m apart; the paper's start/goal as the fallback."""
    from crowdfm.sim import scenario as sc
    from crowdfm.sim.barn import barn_scenario
    from crowdfm.sim.procedural import procedural_scenario

    source, _ = FAMILIES[item.family]
    if source == "barn":
        yield barn_scenario(item.layout, agents=item.agents or 0, seed=item.seed)
        return
    if source == "procedural":
        yield procedural_scenario(item.layout, agents=item.agents or 0)
        return
    base = sc.load_scenario(source, agents=item.agents)
    choice = item.layout % 3
    if choice == 1:
        yield sc.load_scenario(source, agents=item.agents, start=base.goal, goal=base.start)
    elif choice == 2:
        rng = np.random.default_rng(item.layout)
        points = [np.array([w.x, w.y]) for w in base.waypoints.values()]
        pairs = [(a, b) for a, b in itertools.permutations(points, 2) if np.linalg.norm(a - b) >= 8.0]
        for k in rng.permutation(len(pairs))[:3]:
            try:
                yield sc.load_scenario(source, agents=item.agents, start=pairs[k][0], goal=pairs[k][1])
            except ScenarioError:
                continue
    yield base


def start_world(item: WorkItem):
    """(World, first Observation) of the first candidate scenario whose start/goal work (a reachable goal)."""
    from crowdfm.sim.world import World

    error = None
    for scenario in candidate_scenarios(item):
        try:
            world = World(scenario)
            return world, world.reset(item.seed)
        except ScenarioError as e:
            error = e
    raise error


# ------------------------------------------------------------------------------------------------ driving
def _rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def time_shift_matrix(basis: BernsteinBasis, shift: float) -> np.ndarray:
    """(n+1, n+1) S such that coeffs @ S.T is the same polynomial started `shift` seconds later (exact: a
    time-shifted polynomial of order n is again one)."""
    p_late = basis.matrices_at(basis.tau + shift / basis.horizon)[0]  # (N, n+1)
    return np.linalg.lstsq(basis.P, p_late, rcond=None)[0]


class HeldPlan:
    """An ego-frame plan carried in the world frame, so that it can be followed between re-plans."""

    def __init__(self, basis: BernsteinBasis, control_dt: float, steps: int):
        self.basis = basis
        self._shift = [time_shift_matrix(basis, k * control_dt) for k in range(steps)]
        self._coeffs: np.ndarray | None = None  # (2, n+1) world frame
        self._age = 0

    def set(self, coeffs_ego: np.ndarray | None, pose: np.ndarray) -> None:
        """Hold `coeffs_ego` (2, n+1) planned at `pose` (3,); None holds nothing (brake)."""
        self._age = 0
        self._coeffs = None if coeffs_ego is None else _rotation(pose[2]) @ coeffs_ego + pose[:2, None]

    def plan(self, pose: np.ndarray) -> Plan:
        """The held plan, `age` control steps later, in the ego frame of `pose`."""
        if self._coeffs is None or self._age >= len(self._shift):
            return Plan(coeffs=np.zeros((2, self.basis.num_coeffs)), waypoints=np.zeros((self.basis.num_samples, 2)), safe=False)
        shifted = self._coeffs @ self._shift[self._age].T  # (2, n+1) world frame
        self._age += 1
        ego = _rotation(pose[2]).T @ (shifted - pose[:2, None])
        return Plan(coeffs=ego, waypoints=self.basis.positions(ego))


class OUNoise:
    """Ornstein-Uhlenbeck noise on (v, omega) with stationary std `sigma` (2,) and correlation time `tau`."""

    def __init__(self, sigma: np.ndarray, tau: float, dt: float, rng: np.random.Generator):
        self.decay = math.exp(-dt / tau)
        self.sigma = np.asarray(sigma, float)
        self.rng = rng
        self.state = self.sigma * rng.standard_normal(2)

    def __call__(self) -> np.ndarray:
        self.state = self.decay * self.state + self.sigma * math.sqrt(1 - self.decay**2) * self.rng.standard_normal(2)
        return self.state


@dataclass
class EpisodeResult:
    """What one work item produced."""

    index: int
    samples: list[ExpertSample]
    steps: int
    outcome: str
    """a World outcome, "max_steps", or "unplayable" (no start/goal of the item has a path)"""
    unlabelled: int
    """labelled states where the expert found no collision-free trajectory (not saved)"""


def run_episode(config: GenerateConfig, item: WorkItem) -> EpisodeResult:
    """Roll out one work item and return its labelled samples."""
    try:
        world, obs = start_world(item)
    except ScenarioError:  # no start/goal of this item has a path (a layout the global planner cannot solve)
        return EpisodeResult(item.index, [], 0, "unplayable", 0)
    expert = CEMPlanner(CEMConfig.preset(config.expert_preset, seed=item.seed))
    driver = None if item.executor in ("expert", "noisy") else make_planner(item.executor)
    held = HeldPlan(DEFAULT_BASIS, world.config.control_dt, config.label_every)
    noise = OUNoise(np.array([config.noise_v, config.noise_omega]), config.noise_time, world.config.control_dt,
                    np.random.default_rng([item.seed, 1])) if item.executor == "noisy" else None
    controller = Controller()
    samples, unlabelled, outcome, step = [], 0, "max_steps", 0
    for step in range(config.max_steps):
        if step % config.label_every == 0:
            seen = obs if config.expert_future == 0 else foresight_observation(world, obs, config.expert_future)
            modes = expert.expert_modes(seen, max_modes=config.max_modes, min_distance=config.mode_distance)
            coeffs, costs, residuals = (np.asarray(m, np.float64) for m in modes)  # (K, 2, n+1), (K,), (K,)
            if len(coeffs):
                samples.append(ExpertSample(obs, coeffs, costs, residuals, item.world, item.seed, step, item.executor))
            else:
                unlabelled += 1
            held.set(coeffs[0] if len(coeffs) else None, world.robot.pose)
        plan = held.plan(world.robot.pose) if driver is None else driver.plan(obs)
        v, omega = controller.command(plan)
        if noise is not None:
            v, omega = np.array([v, omega]) + noise()
        obs, result = world.step(float(v), float(omega))
        if result is not None:
            outcome = result
            break
    return EpisodeResult(item.index, samples, step + 1, outcome, unlabelled)


def episode_record(config: GenerateConfig, result: EpisodeResult) -> dict:
    """What the manifest keeps of one episode (meta["episodes"]): the item, its outcome, steps and samples."""
    item = work_item(config, result.index)
    return {"index": result.index, "family": item.family, "agents": item.agents, "seed": item.seed,
            "executor": item.executor, "outcome": result.outcome, "steps": result.steps,
            "samples": len(result.samples), "unlabelled": result.unlabelled}


# ------------------------------------------------------------------------------------------------ the job
def _open_store(out: Path, config: GenerateConfig) -> ShardStore:
    """The dataset folder, new or resumed; a resumed one must have been made with the same configuration."""
    store = ShardStore(out, schema=make_schema(max_modes=config.max_modes))
    previous = store.meta.get("config")
    if previous is not None:
        previous = {**ADDED_FIELDS, **previous}
    if previous is None:
        store.meta.update(config=config.as_json(), next_item=0, runs=[])
    elif previous != config.as_json():
        diff = {k: (previous.get(k), v) for k, v in config.as_json().items() if previous.get(k) != v}
        raise ConfigError(f"{out} was generated with another configuration (field: (on disk, now)): {diff}")
    store.remove_stale_temporaries()
    return store


def generate(out: str | Path, samples: int, config: GenerateConfig, workers: int = 2, progress: bool = True,
             torch_threads: int = DEFAULT_TORCH_THREADS, ray: str | None = None) -> dict:
    """Generate (or resume, or extend) the dataset at `out` until it holds >= `samples` samples. Returns a
    summary of this run (also appended to the manifest's meta["runs"]). Every process that plans (this one with
    workers=0, else each worker or Ray task) runs torch at `torch_threads` threads (crowdfm.threads).

    The episodes run on a crowdfm.parallel executor: this process (workers=0), a pool of `workers` spawned
    processes, or Ray tasks when `ray` is given ("local": a Ray instance here with `workers` CPUs, all when
    workers <= 1; or a cluster address). The episodes return their samples and this process writes the shards,
    in item order, so every executor gives the same dataset."""
    import torch
    from tqdm import tqdm

    if not (isinstance(samples, int) and samples >= 1):
        raise ConfigError(f"samples must be an integer >= 1, got {samples!r}")
    if not (isinstance(workers, int) and workers >= 0):
        raise ConfigError(f"workers must be an integer >= 0 (0: in this process), got {workers!r}")
    check_threads(torch_threads)
    store = _open_store(ensure_output_dir(out, "out"), config)
    start_samples, start_time = store.num_samples, time.perf_counter()
    outcomes: Counter = Counter()
    unlabelled = steps = 0
    threads = torch.get_num_threads()
    if ray is not None:
        pool = RayExecutor(ray, torch_threads, num_cpus=workers if workers > 1 else None)
    elif workers == 0:
        pool = InProcessExecutor(torch_threads)
    else:
        pool = PoolExecutor(workers, torch_threads)  # spawned workers
    ahead = max(1, 2 * (pool.cpus if ray is not None else workers))  # items in flight
    bar = tqdm(total=samples, initial=min(start_samples, samples), unit="sample", disable=not progress)
    pending: deque = deque()
    items = itertools.count(store.meta["next_item"])
    buffer: list[EpisodeResult] = []
    try:
        while store.num_samples < samples:
            while len(pending) < ahead:
                i = next(items)
                pending.append(pool.submit(run_episode, config, work_item(config, i)))
            result = pending.popleft().result()
            buffer.append(result)
            outcomes[result.outcome] += 1
            unlabelled += result.unlabelled
            bar.update(len(result.samples))
            if len(buffer) == config.episodes_per_shard:
                first = buffer[0].index
                store.meta["next_item"] = first + len(buffer)
                rows = [s for r in buffer for s in r.samples]
                if not rows:
                    raise DataError(f"work items {first}..{store.meta['next_item'] - 1} gave no labelled state: "
                                    f"the expert found no collision-free trajectory anywhere (outcomes {dict(outcomes)})")
                store.meta.setdefault("episodes", []).extend(episode_record(config, r) for r in buffer)
                store.append(stack_samples(rows, config.max_modes), name=f"shard_{first // config.episodes_per_shard:05d}.h5")
                steps += sum(r.steps for r in buffer)
                buffer = []
    finally:
        pool.shutdown(cancel=True)  # the items fetched ahead are not needed
        bar.close()
        torch.set_num_threads(threads)
    seconds = time.perf_counter() - start_time
    made = store.num_samples - start_samples
    run = {
        "samples": made,
        "seconds": round(seconds, 3),
        "samples_per_second": round(made / seconds, 3) if seconds > 0 else 0.0,
        "workers": workers,
        "executor": pool.kind,
        "outcomes": dict(outcomes),
        "unlabelled_states": unlabelled,
        "control_steps": steps,
        "total_samples": store.num_samples,
    }
    store.meta["runs"].append(run)
    store.save_manifest()
    return run


def generate_data(
    out: str,
    samples: int,
    workers: int = 2,
    seed: int = 0,
    worlds: tuple[str, ...] = DEFAULT_WORLDS,
    episodes_per_shard: int = 24,
    label_every: int = 5,
    max_steps: int = 300,
    expert_preset: str = "fast",
    executors: tuple[str, ...] = ("expert", "noisy", "dwa", "goal"),
    expert_future: float = 0.0,
    torch_threads: int = DEFAULT_TORCH_THREADS,
    ray: str | None = None,
) -> int:
    """Make the expert dataset: closed-loop rollouts labelled by the cem expert, in resumable HDF5 shards.

    Args:
        out: dataset folder (created; an existing one is resumed or extended: same settings required).
        samples: stop once the dataset holds at least this many samples.
        workers: worker processes (0: run in this process).
        seed: global seed; the same seed gives the same samples, however the job is interrupted and resumed.
        worlds: world families to cycle over: the default mix (barn, procedural, social_contexts, lobby_5,
            lobby_15, lobby_25, cumberland, freiburg) and the paper's benchmark worlds at its crowd sizes
            (cumberland_35, lobby_35, freiburg_35).
        episodes_per_shard: episodes per shard (a killed job loses at most one shard of work).
        label_every: control steps between labelled states.
        max_steps: control steps per episode at most.
        expert_preset: the cem expert's preset.
        executors: who drives, drawn per episode: expert, noisy (expert + noise) or a registered planner (crowdfm:
            a DAgger round, the learned planner drives and the expert labels what it visits).
        expert_future: seconds of the crowd's actual future the labelling expert plans against (the crowd rolled
            forward on a copy; 0: the present only, like the student).
        torch_threads: torch threads of each process that plans (this one with --workers 0, else each worker).
        ray: run the episodes as Ray tasks: "local" (a Ray instance here, --workers CPUs) or a Ray cluster
            address (its nodes need crowdfm installed); the shards are written here. Needs 'crowdfm[ray]'.
    """
    config = GenerateConfig(seed=seed, worlds=tuple(worlds), episodes_per_shard=episodes_per_shard,
                            label_every=label_every, max_steps=max_steps, expert_preset=expert_preset,
                            executors=tuple(executors), expert_future=float(expert_future))
    run = generate(out, samples, config, workers=workers, torch_threads=torch_threads, ray=ray)
    print(f"{run['samples']} new samples in {run['seconds']:.1f} s: {run['samples_per_second']:.1f} samples/s "
          f"with {workers} workers; {run['total_samples']} in {out}; outcomes {run['outcomes']}")
    return 0
