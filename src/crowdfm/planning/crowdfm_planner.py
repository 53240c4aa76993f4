"""The Crowd-FM planners (paper section III): flow samples -> guidance -> PRIEST projection -> selection.

One cycle of `crowdfm`:
1. encode the observation once (context tokens C);
2. draw K trajectories by Euler integration of the flow, each step guided by -lambda grad L_collision;
3. refine all K with the PRIEST projection (initial position/velocity/acceleration pinned, collision, speed and
   acceleration constraints), which also gives each candidate's residual ("optimizer cost");
4. select: the learned scorer (when its weights ship), else the cost function J of the `cem` expert
   (collision-free candidates first). No collision-free candidate -> `safe=False` (the controller brakes).

Registered names (the paper's ablations):
    cfm           flow + guidance, selection by the cost function, no projection ("vanilla CFM")
    cfm-noguide   the same with lambda = 0
    crowdfm       flow + guidance + projection + selection (scorer if shipped, else cost)
    crowdfm-cost  flow + guidance + projection + cost-function selection
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.checkpoint import load_model
from crowdfm.models.flow import CollisionGuidance, GuidanceConfig, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.observation import Observation
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.cem import CEMConfig, CEMPlanner
from crowdfm.planning.obstacles import build_obstacles
from crowdfm.trajectory import DEFAULT_BASIS

SHIPPED_FLOW = WEIGHTS_DIR / "flow"
SHIPPED_SCORER = WEIGHTS_DIR / "scorer"


@dataclass(frozen=True)
class CrowdFMConfig:
    checkpoint: str | None = None
    """flow checkpoint folder (model.safetensors + config.json); None: the weights shipped in the package"""
    num_samples: int = 64
    """K, trajectories drawn per cycle"""
    steps: int = 5
    """Euler steps of the flow ODE"""
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    """collision-cost guidance (scale 0 turns it off)"""
    project: bool = True
    """refine the samples with the PRIEST projection"""
    selector: str = "cost"
    """"cost" (the cem expert's J, collision-free first) or "scorer" (the learned scorer)"""
    scorer_checkpoint: str | None = None
    """scorer checkpoint folder; None: the shipped scorer"""
    cost: CEMConfig = field(default_factory=CEMConfig)
    """cost weights and the projection's configuration (shared with the `cem` expert)"""
    seed: int = 0
    """seed of the sampler's torch.Generator (reset() reseeds it)"""

    def __post_init__(self):
        for name in ("num_samples", "steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"CrowdFMConfig.{name} must be an integer >= 1, got {v!r}")
        if self.selector not in ("cost", "scorer"):
            raise ConfigError(f"CrowdFMConfig.selector must be 'cost' or 'scorer', got {self.selector!r}")


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class CrowdFMPlanner:
    """`make_planner("crowdfm")`; `plan(obs) -> Plan` with `timings` encode / flow / projection / selection."""

    def __init__(self, config: CrowdFMConfig | None = None, name: str = "crowdfm"):
        self.config = config or CrowdFMConfig()
        self.name = name
        directory = Path(self.config.checkpoint) if self.config.checkpoint else SHIPPED_FLOW
        if not (directory / "model.safetensors").exists():
            raise CheckpointError(
                f"no flow weights in {directory}: train them with `crowdfm train-flow` and pass "
                f"--planner-config checkpoint=DIR" if self.config.checkpoint else
                f"the package ships no flow weights yet ({directory}); train with `crowdfm train-flow`")
        self.model = load_model(directory).eval()
        self.selector = CEMPlanner(self.config.cost)  # its J and collision test are "the cost function"
        self.projection = self.selector.projection
        self.scorer = None
        if self.config.selector == "scorer":
            from crowdfm.models.scorer_checkpoint import load_scorer  # imported here: only this block needs it

            scorer_dir = Path(self.config.scorer_checkpoint) if self.config.scorer_checkpoint else SHIPPED_SCORER
            if not (scorer_dir / "model.safetensors").exists():
                raise CheckpointError(
                    f"selector 'scorer': no scorer weights in {scorer_dir}; train them with `crowdfm train-scorer`"
                    + ("" if self.config.scorer_checkpoint else " (the package ships none yet)")
                    + ", or use selector=cost (planner crowdfm-cost)")
            self.scorer = load_scorer(scorer_dir)
        self.generator = torch.Generator()
        self.reset()

    def reset(self) -> None:
        self.generator.manual_seed(self.config.seed)

    @torch.inference_mode()  # no autograd bookkeeping at all: ~7% off the U-Net's forward on a CPU
    def plan(self, observation: Observation) -> Plan:
        cfg = self.config
        t_total = t0 = time.perf_counter()
        obs = observation.sanitized()  # NaN points/tracks masked; a NaN robot state raises
        inputs = observation_batch([obs])
        context = self.model.encode(inputs)
        timings = {"encode": _ms(t0)}

        t0 = time.perf_counter()
        guidance = CollisionGuidance(cfg.guidance, inputs) if cfg.guidance.scale > 0 else None
        xi = sample(self.model, context, cfg.num_samples, steps=cfg.steps, generator=self.generator,
                    guidance=guidance)[0]  # (K, 2, n+1) ego frame, metres
        timings["flow"] = _ms(t0)

        t0 = time.perf_counter()
        pcfg = cfg.cost.projection
        if cfg.project:
            proj_obs = build_obstacles(obs, pcfg.num_static, pcfg.num_dynamic, pcfg.point_radius, pcfg.ped_radius)
            init = torch.as_tensor(np.stack([np.zeros(2), obs.velocity, obs.acceleration]), dtype=torch.float32)[None]
            xi, residual, _ = self.projection.project(xi, init, proj_obs.states, proj_obs.mask, proj_obs.radii)
        else:
            residual = torch.zeros(len(xi))
        timings["projection"] = _ms(t0)

        t0 = time.perf_counter()
        cost_obs = build_obstacles(obs, None, None, pcfg.point_radius, pcfg.ped_radius)
        times = torch.as_tensor(DEFAULT_BASIS.times, dtype=torch.float32)
        cost_obstacles = (cost_obs.predict(times)[None], cost_obs.mask[None], cost_obs.radii)
        free, clearance = self.selector.collision_free(xi, cost_obstacles)
        if self.scorer is not None:
            rank = -self.scorer(inputs, xi[None], None)[0]  # (K,) minus the logits
        else:
            reference = torch.stack([torch.zeros(2), self.selector.reference_end(obs)])  # (2, 2) the reference line
            rank = self.selector.score(xi, residual, reference, cost_obstacles)  # (K,) J
        order = torch.argsort(rank, stable=True)
        order = order[torch.argsort((~free[order]).to(torch.int8), stable=True)]  # collision-free first
        best = int(order[0])
        timings["selection"] = _ms(t0)
        timings["total"] = _ms(t_total)
        coeffs = xi.numpy()
        return Plan(
            coeffs=coeffs[best],
            waypoints=DEFAULT_BASIS.positions(coeffs[best]).astype(np.float32),
            safe=bool(free[best]),
            candidates=coeffs,
            costs=rank.numpy(),
            chosen=best,
            timings=timings,
            info={"residual": float(residual[best]), "clearance": float(clearance[best]),
                  "num_collision_free": int(free.sum())},
        )


def _variant(name: str, **changes):
    def factory(config: CrowdFMConfig | None = None, **overrides) -> CrowdFMPlanner:
        base = config or CrowdFMConfig()
        if name == "crowdfm" and "selector" not in overrides and (SHIPPED_SCORER / "model.safetensors").exists():
            changes_here = {**changes, "selector": "scorer"}
        else:
            changes_here = changes
        return CrowdFMPlanner(replace(base, **{**changes_here, **overrides}), name=name)

    register_planner(name)(factory)


_variant("cfm", project=False, selector="cost")
_variant("cfm-noguide", project=False, selector="cost", guidance=GuidanceConfig(scale=0.0))
_variant("crowdfm")
_variant("crowdfm-cost", selector="cost")
