"""The Crowd-FM planners (paper section III): flow samples -> guidance -> PRIEST projection -> selection.

One cycle of `crowdfm` (`CrowdFMPlanner.plan`), file by file:
1. `crowdfm.models.flow`: encode the observation once (context tokens C);
2. `crowdfm.models.flow.sample` with `crowdfm.planning.guidance.CollisionGuidance`: K trajectories by
   integrating the flow ODE (Euler, or `solver` / `schedule`), each evaluation guided by -lambda grad L_collision against the obstacle set
   (`crowdfm.planning.obstacles`) at the safety model's guidance distances;
3. `crowdfm.planning.projection`: refine all K with the PRIEST projection (initial position/velocity/acceleration
   pinned, collision, speed and acceleration constraints), which also gives each candidate's residual;
4. `crowdfm.planning.selection`: rank by the learned scorer (`selector="scorer"`, `crowdfm.models.scorer`) or by
   the cost function J (`selector="cost"`), with the safety model's tiers (`CostFunction.select`: collision-free
   candidates first, those with a margin before them; when none is free, the best-ranked or, with `evade`, the
   candidate or straight stop that keeps clearest over the next seconds). `Plan.safe` is the one definition
   (`plan_safety`): the chosen trajectory is contact-free over the first second; else the controller brakes.

Registered names (the paper's ablations):
    cfm           flow + guidance, selection by the cost function, no projection ("vanilla CFM")
    cfm-noguide   the same with lambda = 0
    crowdfm         flow + guidance + projection + cost-function selection, with CROWDFM_SAFETY (the shipped pipeline)
    crowdfm-scorer  the same, selecting with the shipped learned scorer (the paper's selection; see SELECTOR_CHOICE)
    crowdfm-fast    crowdfm with the reflowed flow (SHIPPED_REFLOW) at 2 steps, guidance at the predicted endpoint:
                    two U-Net passes a cycle instead of five (see FAST_CHOICE)
A name only sets defaults (projection, guidance, selector, safety): a `config` passed to it is used as it is, and
fields given as keywords override either (`make_planner("crowdfm", selector="scorer")` selects with the scorer).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.checkpoint import load_model
from crowdfm.models.flow import SCHEDULES, SOLVERS, FlowModel, draw_noise, sample
from crowdfm.models.frozen import FrozenEncoder, FrozenField, FrozenScorer
from crowdfm.models.inputs import observation_batch
from crowdfm.observation import Observation
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.guidance import CollisionGuidance, GuidanceConfig
from crowdfm.planning.obstacles import ObstacleSet, nearest_rows
from crowdfm.planning.projection import Projection, ProjectionConfig, initial_state
from crowdfm.planning.selection import Clearance, CostConfig, CostFunction, SafetyModel, plan_safety
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS

MAX_STEPS = 100
"""the most ODE steps a planning cycle may take (each is one or two U-Net passes, ~4-6 ms each on one core)"""
MAX_SAMPLES = 4096
"""the most trajectories a planning cycle may draw"""
MAX_SPLIT = 8
"""the most threads a cycle's candidates may be split over"""

SHIPPED_FLOW = WEIGHTS_DIR / "flow"
SHIPPED_REFLOW = WEIGHTS_DIR / "flow_reflow"
"""the shipped flow reflowed on its own 5-step samples (`crowdfm train-flow --init shipped --reflow-steps 5`, README
"The shipped weights"): the same samples in 1-2 steps; `crowdfm-fast` samples it in 2"""
SHIPPED_SCORER = WEIGHTS_DIR / "scorer"
KEEP_GOING_MIN_SPEED = 0.2
"""m/s: below it `keep_going` adds no constant-velocity candidate (`crowdfm.data.human.HumanConfig.stationary_speed`:
people slower than this count as standing)"""


@dataclass(frozen=True)
class CrowdFMConfig:
    checkpoint: str | None = None
    """flow checkpoint folder (model.safetensors + config.json); None: the weights shipped in the package"""
    num_samples: int = 64
    """K, trajectories drawn per cycle"""
    steps: int = 5
    """steps of the flow ODE (intervals of the time grid; `solver` sets the network evaluations per step)"""
    solver: str = "euler"
    """ODE solver of the flow (`crowdfm.models.flow.SOLVERS`): "euler" (what the flow was trained and measured
    with), "midpoint" / "heun" (2 evaluations a step), "ab2" (Adams-Bashforth, 1 evaluation a step)"""
    schedule: str = "uniform"
    """time grid of the ODE steps (`crowdfm.models.flow.SCHEDULES`): "uniform", "late", "early"; see
    docs and bench/bench_solvers.py for what each costs and gives"""
    split: int = 1
    """run the K candidates as this many parts, each on its own thread (flow and projection; the noise is drawn
    once, so the candidates are the same up to float rounding): 2 uses two cores for one cycle. The rule for
    choosing it (2 only on cores of its own), with what was measured, is `crowdfm.threads.cycle_split`"""
    freeze: bool = True
    """run the networks (encoder, U-Net, scorer) as frozen TorchScript (`crowdfm.models.frozen`): the same
    results up to float rounding in less time on a CPU; False: the eager modules"""
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    """collision-cost guidance (scale 0 turns it off)"""
    project: bool = True
    """refine the samples with the PRIEST projection"""
    keep_going: bool = False
    """make the last of the K candidates the constant-velocity path (the robot keeps its present velocity over
    the horizon) instead of a flow sample, when the robot moves at KEEP_GOING_MIN_SPEED or more (standing, that
    path is standing still, which the selection's stop option already is; offered to a standing robot, the
    scorer trained on walking people chose it every cycle and the robot never left its start); it is projected
    and selected like the others"""
    selector: str = "cost"
    """"cost" (the cost function J, collision-free first) or "scorer" (the learned scorer, collision-free first)"""
    scorer_checkpoint: str | None = None
    """scorer checkpoint folder; None: the shipped scorer"""
    cost: CostConfig = field(default_factory=CostConfig)
    """the cost function's weights and reference line (selection with selector="cost")"""
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    """the PRIEST projection (with project=True)"""
    safety: SafetyModel = field(default_factory=SafetyModel)
    """how far to keep from people and points: guidance, projection, collision hinge, collision-free test"""
    robot: RobotSpec = field(default_factory=RobotSpec)
    """the robot (radius, speed and acceleration bounds)"""
    seed: int = 0
    """seed of the sampler's torch.Generator (reset() reseeds it)"""

    def __post_init__(self):
        for name, high in (("num_samples", MAX_SAMPLES), ("steps", MAX_STEPS), ("split", MAX_SPLIT)):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and 1 <= v <= high):
                raise ConfigError(f"CrowdFMConfig.{name} must be an integer in [1, {high}], got {v!r}")
        if self.selector not in ("cost", "scorer"):
            raise ConfigError(f"CrowdFMConfig.selector must be 'cost' or 'scorer', got {self.selector!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"CrowdFMConfig.seed must be an integer, got {self.seed!r}")
        for name, cls in (("guidance", GuidanceConfig), ("cost", CostConfig), ("projection", ProjectionConfig),
                          ("safety", SafetyModel), ("robot", RobotSpec)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"CrowdFMConfig.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")
        for name in ("project", "freeze", "keep_going"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"CrowdFMConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if self.split > self.num_samples:
            raise ConfigError(f"CrowdFMConfig.split must be at most num_samples = {self.num_samples}, got {self.split}")
        if self.solver not in SOLVERS:
            raise ConfigError(f"CrowdFMConfig.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.schedule not in SCHEDULES:
            raise ConfigError(f"CrowdFMConfig.schedule must be one of {SCHEDULES}, got {self.schedule!r}")

    def cost_function(self) -> CostFunction:
        """The cost function this configuration selects with (weights, safety model, robot)."""
        return CostFunction(self.cost, self.safety, self.robot)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class CrowdFMPlanner:
    """`make_planner("crowdfm")`; `plan(obs) -> Plan` with `timings` encode / flow / projection / selection."""

    def __init__(self, config: CrowdFMConfig | None = None, name: str = "crowdfm", model: FlowModel | None = None):
        """`model`: an already loaded flow model to use instead of loading `config.checkpoint`."""
        self.config = config or CrowdFMConfig()
        self.name = name
        if model is None:
            directory = Path(self.config.checkpoint) if self.config.checkpoint else SHIPPED_FLOW
            if not (directory / "model.safetensors").exists():
                raise CheckpointError(
                    f"no flow weights in {directory}: train them with `crowdfm train-flow` and pass "
                    f"--planner-config checkpoint=DIR" if self.config.checkpoint else
                    f"the package ships no flow weights yet ({directory}); train with `crowdfm train-flow`")
            model = load_model(directory)
        self.model = model.eval()
        # The networks as frozen TorchScript (the same results up to float rounding), or the eager modules.
        self.velocity = FrozenField(self.model) if self.config.freeze else None  # None: model.velocity
        self.encode = FrozenEncoder(self.model) if self.config.freeze else self.model.encode
        self.cost = self.config.cost_function()
        self.projection = Projection(self.config.projection, robot=self.config.robot)
        self.scorer = None
        if self.config.selector == "scorer":
            from crowdfm.models.scorer_checkpoint import load_scorer  # imported here: only this block needs it

            scorer_dir = Path(self.config.scorer_checkpoint) if self.config.scorer_checkpoint else SHIPPED_SCORER
            if not (scorer_dir / "model.safetensors").exists():
                raise CheckpointError(
                    f"selector 'scorer': no scorer weights in {scorer_dir}; train them with `crowdfm train-scorer`"
                    + ("" if self.config.scorer_checkpoint else " (the package ships none yet)")
                    + ", or use selector=cost (planner crowdfm)")
            self.scorer = load_scorer(scorer_dir).eval()
        self.score = None if self.scorer is None else (
            FrozenScorer(self.scorer) if self.config.freeze else lambda inputs, xi: self.scorer(inputs, xi, None))
        self.generator = torch.Generator()
        self._pool = ThreadPoolExecutor(self.config.split - 1) if self.config.split > 1 else None
        self.reset()

    def reset(self) -> None:
        self.generator.manual_seed(self.config.seed)

    def _model_view(self, obs: Observation) -> Observation:
        """What the networks see of `obs`: at most the encoder's `max_peds` tracks (the nearest). Guidance,
        projection and costs still see every track."""
        max_peds = self.model.config.encoder.max_peds
        if len(obs.peds) <= max_peds:
            return obs
        peds, peds_mask = nearest_rows(obs.peds, obs.peds_mask, max_peds)
        return replace(obs, peds=peds, peds_mask=peds_mask)

    @torch.inference_mode()  # no autograd bookkeeping at all: ~7% off the U-Net's forward on a CPU
    def candidates(self, obs: Observation, generator: torch.Generator | None = None,
                   timings: dict | None = None, obstacles: ObstacleSet | None = None,
                   ) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Steps 1-3 of a cycle on a sanitized observation: K candidates (K, 2, n+1) (ego frame, metres), their
        projection residuals (K,) (zeros without projection) and the model inputs. `generator` defaults to the
        planner's own; `timings` (ms per stage) is filled in when given; `obstacles`: `config.safety.obstacles(obs)`
        (every slot) when the caller has it, else built here (guidance and projection take their nearest)."""
        cfg, timings = self.config, {} if timings is None else timings
        everything = cfg.safety.obstacles(obs) if obstacles is None else obstacles
        t0 = time.perf_counter()
        inputs = observation_batch([self._model_view(obs)])
        context = self.encode(inputs)
        timings["encode"] = _ms(t0)

        t0 = time.perf_counter()
        guidance = None
        if cfg.guidance.scale > 0:
            near = everything.nearest(cfg.guidance.max_points, None)  # the nearest points, every pedestrian
            guidance = CollisionGuidance(cfg.guidance, near, cfg.safety.distance(near, "guidance", cfg.robot))
        noise = draw_noise(self.model, cfg.num_samples, generator or self.generator)  # (K, 2, n+1): one draw

        def flow(z: torch.Tensor) -> torch.Tensor:
            return sample(self.model, context, len(z), steps=cfg.steps, generator=self.generator, guidance=guidance,
                          solver=cfg.solver, schedule=cfg.schedule, velocity=self.velocity, noise=z,
                          guide_at=cfg.guidance.at)[0]

        xi = torch.cat(self._parts(flow, noise.chunk(cfg.split)))  # (K, 2, n+1) ego frame, metres
        if cfg.keep_going and float(np.linalg.norm(obs.velocity)) >= KEEP_GOING_MIN_SPEED:
            xi[-1] = torch.as_tensor(DEFAULT_BASIS.straight_line(np.zeros(2), obs.velocity), dtype=xi.dtype)  # v t
        timings["flow"] = _ms(t0)

        t0 = time.perf_counter()
        if cfg.project:
            parts = self._parts(lambda c: project_candidates(self.projection, c, obs, cfg.safety, everything),
                                xi.chunk(cfg.split))
            xi, residual = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        else:
            residual = torch.zeros(len(xi))
        timings["projection"] = _ms(t0)
        return xi, residual, inputs

    def _parts(self, fn, chunks: tuple) -> list:
        """fn over the chunks: the first on this thread, the others on the planner's pool (config.split)."""
        if self._pool is None or len(chunks) == 1:
            return [fn(c) for c in chunks]

        def in_inference_mode(c):  # inference mode is per thread
            with torch.inference_mode():
                return fn(c)

        others = [self._pool.submit(in_inference_mode, c) for c in chunks[1:]]
        return [fn(chunks[0])] + [f.result() for f in others]

    @torch.inference_mode()
    def plan(self, observation: Observation) -> Plan:
        t_total = time.perf_counter()
        obs = observation.sanitized()  # NaN points/tracks masked; a NaN robot state raises
        timings: dict[str, float] = {}
        everything = self.config.safety.obstacles(obs)  # (O,) every point and pedestrian, once a cycle
        xi, residual, inputs = self.candidates(obs, timings=timings, obstacles=everything)

        t0 = time.perf_counter()
        scene = self.cost.scene(obs, everything)
        if self.scorer is not None:
            rank = -self.score(inputs, xi[None])[0]  # (K,) minus the logits
        else:
            rank = self.cost.score(xi, residual, scene)  # (K,) J
        return choose_plan(obs, xi, residual, rank, scene, self.cost, timings, t0, t_total)


def project_candidates(projection: Projection, xi: torch.Tensor, obs: Observation, safety: SafetyModel,
                       obstacles: ObstacleSet | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The PRIEST projection of candidates xi (K, 2, n+1) (ego frame) on a sanitized observation: the nearest
    `num_static` points and `num_dynamic` pedestrians of the projection's config at the safety model's projection
    distances, the initial state pinned -> (projected (K, 2, n+1), residual (K,)). `obstacles`:
    `safety.obstacles(obs)` (every slot) when the caller has it, else built here."""
    cfg = projection.config
    everything = safety.obstacles(obs) if obstacles is None else obstacles
    near = everything.nearest(cfg.num_static, cfg.num_dynamic)
    xi, residual, _ = projection.project(xi, initial_state(obs), near.states, near.mask,
                                         safety.distance(near, "projection", projection.robot))
    return xi, residual


def choose_plan(obs: Observation, xi: torch.Tensor, residual: torch.Tensor, rank: torch.Tensor, scene, cost: CostFunction,
                timings: dict, t_selection: float, t_total: float, command_of=None) -> Plan:
    """The Plan of a candidate set: `cost.select` (the safety model's tiers over `rank`, lower is better), the one
    `Plan.safe` definition (`plan_safety`), candidates, costs and info. xi (K, 2, n+1) and residual (K,) as the
    projection left them; t_selection / t_total: perf_counter() at the start of the selection / of the cycle (for
    `timings`, whose "total" ends with the selection); `command_of`: None, or a callable coeffs (2, n+1) ->
    (v, omega) that makes the Plan's command from the chosen trajectory."""
    choice = cost.select(xi, rank, scene)
    timings["selection"] = _ms(t_selection)
    timings["total"] = _ms(t_total)
    coeffs, best = choice.candidates.numpy(), choice.index
    safe, clearance_now = plan_safety(coeffs[best], obs, cost.safety, cost.robot, obstacles=scene.obstacles)
    costs = np.concatenate([rank.numpy(), np.full(len(coeffs) - len(rank), np.inf, np.float32)])
    return Plan(
        coeffs=coeffs[best],
        waypoints=DEFAULT_BASIS.positions(coeffs[best]).astype(np.float32),
        safe=safe,
        evasive=choice.tier == "evade",
        candidates=coeffs,
        costs=costs,
        chosen=best,
        command=command_of(coeffs[best]) if command_of is not None else None,
        timings=timings,
        info={"residual": float(residual[best]) if best < len(residual) else 0.0,
              "clearance": float(choice.clearance[best]), "clearance_safe_horizon": clearance_now,
              "num_collision_free": int(choice.free[:len(rank)].sum()), "tier": choice.tier,
              "option": choice.option(len(rank))},
    )


def _variant(name: str, **defaults):
    """Register `name`: a CrowdFMPlanner whose config is `config` when one is given (used as it is), else the
    default config with the name's `defaults`; keyword fields override either."""

    def factory(config: CrowdFMConfig | None = None, **overrides) -> CrowdFMPlanner:
        base = config if config is not None else replace(CrowdFMConfig(), **defaults)
        return CrowdFMPlanner(replace(base, **overrides), name=name)

    register_planner(name)(factory)


_variant("cfm", project=False, selector="cost")
_variant("cfm-noguide", project=False, selector="cost", guidance=GuidanceConfig(scale=0.0))
CROWDFM_SAFETY = SafetyModel(projection=Clearance(ped=0.3, point=0.1), guidance=Clearance(ped=0.3, point=0.5),
                              ped_growth=0.2, prefer=0.15, evade=True, ghost_radius=0.35)
"""the safety model of the full pipeline (crowdfm, crowdfm-scorer): wider projection and guidance margins around
people, a collision-free margin around people that grows 0.2 m per second of look-ahead, a margin tier in the
selection, evasion when nothing is collision-free, LiDAR returns on tracked people left out. Paired against
SafetyModel()'s defaults on seeds 1000-1049 (35 pedestrians; README "Safety-model switches"): lobby_35 42/50
against 31/50 (13 : 2, exact McNemar p = 0.0074), freiburg_35 22/50 against 9/50 (15 : 2, p = 0.0023). The growth
(0.2 m/s: the simulator's median prediction error grows at 0.18-0.27 m/s, `bench/prediction_error.py`) against
none, seeds 1000-1049 (README "Margins that grow with look-ahead"): lobby_35 48/50 against 36/50 (13 : 1,
p = 0.0018), freiburg_35 37/50 against 26/50 (20 : 9, p = 0.061), cumberland_35 44/50 against 43/50 (6 : 5, p = 1).
The flow-only baselines cfm and cfm-noguide keep SafetyModel() (the paper's vanilla CFM)."""

SELECTOR_CHOICE = "cost"
"""the shipped pipeline's selector. The learned scorer (`crowdfm-scorer`) against the cost function on the benchmark
of record's seeds 1000-1099 (35 pedestrians, CROWDFM_SAFETY, README "The benchmark of record"): lobby_35 95 against
99/100 (only the scorer : only the cost 1 : 5, exact McNemar p = 0.22), freiburg_35 69 against 72 (19 : 22,
p = 0.76), cumberland_35 88 against 100 (0 : 12, p = 0.0005); over the three worlds 20 : 39 (p = 0.018). So
`crowdfm` selects with the cost function until a scorer is not worse in closed loop (the scorer issue)."""

_variant("crowdfm", selector=SELECTOR_CHOICE, safety=CROWDFM_SAFETY)
_variant("crowdfm-scorer", selector="scorer", safety=CROWDFM_SAFETY)

FAST_CHOICE = dict(checkpoint=str(SHIPPED_REFLOW), steps=2, guidance=GuidanceConfig(scale=50.0, at="endpoint"))
"""what `crowdfm-fast` changes in `crowdfm`. `crowdfm eval-flow --samples 200` (README "`crowdfm-fast`: the reflowed
flow at 2 steps", which also has its cycle time: 20.6 ms against 39.6 on one quiet core):
guidance + projection collision-free 0.807 and best-of-K 0.096 m against the 5-step pipeline's 0.777 and 0.102
(at 2 steps with the guidance as `crowdfm` has it, lambda 100 at the current sample: 0.684 and 0.115). Closed loop,
paired with the benchmark of record's `crowdfm` on seeds 1000-1049: lobby_35 46 against 50 (only crowdfm 4 : 0,
exact McNemar p = 0.125), freiburg_35 37 against 36 (7 : 8, p = 1), cumberland_35 46 against 50 (4 : 0,
p = 0.125); 15 : 8 over the three (p = 0.21). Not shown worse, but 7 fewer successes in 150: so it is not the
default."""

_variant("crowdfm-fast", selector=SELECTOR_CHOICE, safety=CROWDFM_SAFETY, **FAST_CHOICE)
