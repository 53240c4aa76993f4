"""The CrowdSurfer baseline (`make_planner("crowdsurfer")`): VQ-VAE + PixelCNN prior samples -> PRIEST projection
-> cost-function selection, commanded as CrowdSurfer's ROS node commands.

One cycle (`CrowdSurferPlanner.plan`):
1. remember the tracker's report (`crowdfm.models.crowdsurfer.inputs.TrackHistory`: `Observation.peds` every
   cycle; the window holds the reports 0, 0.5, ..., 2 s ago) and build the network inputs (occupancy map of the
   point set, history window, heading);
2. `CrowdSurferModel.sample`: the prior draws `num_samples` code sequences (code by code, or all at once for a
   factorised checkpoint) and the VQ-VAE decodes them to trajectories from the origin;
3. `crowdfm.planning.crowdfm_planner.project_candidates`: the PRIEST projection (the same as `crowdfm`'s: initial
   state pinned, the nearest points and pedestrians, the safety model's distances), with each residual;
4. `choose_plan`: the cost function J ranks them (collision-free first, the safety model's tiers), the one
   `Plan.safe` definition; the command is CrowdSurfer's (`CommandConfig`): the chosen coefficients times 0.8, the
   mean velocity of their first 6 of 50 samples gives v = |v| cos(angle) and omega = angle / 0.3 s, and the robot
   stands (v = 0, omega x 1.5) while a tracked pedestrian is within 1.2 m. (The public node counts only people with
   x >= 0 and y >= 0, one quadrant, in that test; here every track counts.) The controller clips the command to
   the robot's limits and brakes when the plan is not safe.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.crowdsurfer.checkpoint import load_crowdsurfer
from crowdfm.models.crowdsurfer.inputs import TrackHistory, network_inputs
from crowdfm.models.crowdsurfer.model import CrowdSurferModel
from crowdfm.observation import Observation
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.crowdfm_planner import (
    MAX_SAMPLES,
    choose_plan,
    project_candidates,
)
from crowdfm.planning.projection import Projection, ProjectionConfig
from crowdfm.planning.selection import CostConfig, CostFunction, SafetyModel
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS

SHIPPED_CROWDSURFER = WEIGHTS_DIR / "crowdsurfer"


def _positive(owner: str, **values) -> None:
    for name, v in values.items():
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"{owner}.{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class CommandConfig:
    """CrowdSurfer's velocity command from the chosen trajectory (its ROS node's constants)."""

    scale: float = 0.8
    """the chosen coefficients are multiplied by this before the command is read off them"""
    samples: int = 6
    """the command's velocity is the mean over the first this many of the trajectory's samples (6 of 50: 0.6 s)"""
    turn_time: float = 0.3
    """omega = (angle of that velocity) / turn_time, s (the public node's 6 * 5 * 0.01)"""
    stop_distance: float = 1.2
    """v = 0 while a tracked pedestrian's centre is within this distance of the robot's, m"""
    stop_turn_factor: float = 1.5
    """omega is multiplied by this while standing for a pedestrian"""

    def __post_init__(self):
        _positive("CommandConfig", scale=self.scale, turn_time=self.turn_time, stop_distance=self.stop_distance,
                  stop_turn_factor=self.stop_turn_factor)
        if isinstance(self.samples, bool) or not (isinstance(self.samples, int) and 1 <= self.samples <= DEFAULT_BASIS.num_samples):
            raise ConfigError(f"CommandConfig.samples must be an integer in [1, {DEFAULT_BASIS.num_samples}], got {self.samples!r}")


def crowdsurfer_command(coeffs: np.ndarray, obs: Observation, config: CommandConfig = CommandConfig()) -> tuple[float, float]:
    """(v, omega) from the chosen coefficients (2, n+1) (ego frame) by CrowdSurfer's rule (`CommandConfig`); the
    observation's tracks decide the stop. Non-finite values give (0, 0)."""
    velocity = DEFAULT_BASIS.velocities(np.asarray(coeffs, np.float64) * config.scale)[: config.samples].mean(axis=0)
    speed, angle = float(np.hypot(*velocity)), float(np.arctan2(velocity[1], velocity[0]))
    v, omega = speed * math.cos(angle), angle / config.turn_time
    tracks = obs.peds[obs.peds_mask & np.all(np.isfinite(obs.peds), axis=1), :2]
    if len(tracks) and float(np.min(np.hypot(tracks[:, 0], tracks[:, 1]))) <= config.stop_distance:
        v, omega = 0.0, omega * config.stop_turn_factor
    return (v, omega) if math.isfinite(v) and math.isfinite(omega) else (0.0, 0.0)


@dataclass(frozen=True)
class CrowdSurferConfig:
    checkpoint: str | None = None
    """CrowdSurfer checkpoint folder (`crowdfm train-crowdsurfer`); None: the weights shipped in the package"""
    num_samples: int = 50
    """trajectories drawn from the prior per cycle (CrowdSurfer's 50)"""
    cost: CostConfig = field(default_factory=CostConfig)
    """the cost function J that ranks the projected samples"""
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    """the PRIEST projection (the same as `crowdfm`'s)"""
    safety: SafetyModel = field(default_factory=SafetyModel)
    """how far to keep from people and points: projection, collision hinge, collision-free test"""
    command: CommandConfig = field(default_factory=CommandConfig)
    """CrowdSurfer's command rule"""
    robot: RobotSpec = field(default_factory=RobotSpec)
    """the robot (radius, speed and acceleration bounds)"""
    seed: int = 0
    """seed of the prior's sampling generator (reset() reseeds it)"""

    def __post_init__(self):
        if isinstance(self.num_samples, bool) or not (isinstance(self.num_samples, int) and 1 <= self.num_samples <= MAX_SAMPLES):
            raise ConfigError(f"CrowdSurferConfig.num_samples must be an integer in [1, {MAX_SAMPLES}], got {self.num_samples!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"CrowdSurferConfig.seed must be an integer, got {self.seed!r}")
        for name, cls in (("cost", CostConfig), ("projection", ProjectionConfig), ("safety", SafetyModel),
                          ("command", CommandConfig), ("robot", RobotSpec)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"CrowdSurferConfig.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class CrowdSurferPlanner:
    """`make_planner("crowdsurfer")`; `plan(obs) -> Plan` with `timings` encode / prior / projection / selection."""

    def __init__(self, config: CrowdSurferConfig | None = None, name: str = "crowdsurfer",
                 model: CrowdSurferModel | None = None):
        """`model`: an already loaded model to use instead of loading `config.checkpoint`."""
        self.config = config or CrowdSurferConfig()
        self.name = name
        if model is None:
            directory = Path(self.config.checkpoint) if self.config.checkpoint else SHIPPED_CROWDSURFER
            if not (directory / "model.safetensors").exists():
                raise CheckpointError(
                    f"no CrowdSurfer weights in {directory}: train them with `crowdfm train-crowdsurfer` and pass "
                    f"--planner-config checkpoint=DIR" if self.config.checkpoint else
                    f"the package ships no CrowdSurfer weights ({directory}); train them with `crowdfm "
                    f"train-crowdsurfer --data DATA --out DIR` and pass --planner-config checkpoint=DIR")
            model = load_crowdsurfer(directory)
        self.model = model.eval()
        self.cost = CostFunction(self.config.cost, self.config.safety, self.config.robot)
        self.projection = Projection(self.config.projection, robot=self.config.robot)
        self.history = TrackHistory(self.model.config.history)
        self.generator = torch.Generator()
        self.reset()

    def reset(self) -> None:
        """A new episode: reseed the sampler, forget the pedestrian history."""
        self.generator.manual_seed(self.config.seed)
        self.history.reset()

    def inputs(self, obs: Observation, window: tuple[np.ndarray, np.ndarray]) -> dict[str, torch.Tensor]:
        """The network inputs of a sanitized observation and its history window ((T, M, 4), (T, M))."""
        peds, mask = window
        return network_inputs(obs.points[None], obs.points_mask[None], peds[None], mask[None], obs.heading[None],
                              self.model.config.occupancy)

    @torch.inference_mode()
    def candidates(self, obs: Observation, window: tuple[np.ndarray, np.ndarray], generator: torch.Generator | None = None,
                   timings: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Steps 1-3 on a sanitized observation and its history window: the projected candidates (K, 2, n+1) and
        their residuals (K,). `generator` defaults to the planner's own."""
        timings = {} if timings is None else timings
        t0 = time.perf_counter()
        inputs = self.inputs(obs, window)
        condition = self.model.embedding(inputs)  # (1, D)
        timings["encode"] = _ms(t0)
        t0 = time.perf_counter()
        codes = self.model.prior.sample(condition, self.config.num_samples, generator or self.generator)[0]  # (K, L)
        xi = self.model.vqvae.decode_codes(codes)  # (K, 2, n+1) from the origin
        timings["prior"] = _ms(t0)
        t0 = time.perf_counter()
        xi, residual = project_candidates(self.projection, xi, obs, self.config.safety)
        timings["projection"] = _ms(t0)
        return xi, residual

    @torch.inference_mode()
    def plan(self, observation: Observation) -> Plan:
        t_total = time.perf_counter()
        obs = observation.sanitized()  # NaN points/tracks masked; a NaN robot state raises
        self.history.push(obs.peds, obs.peds_mask)
        timings: dict[str, float] = {}
        xi, residual = self.candidates(obs, self.history.window(), timings=timings)
        t0 = time.perf_counter()
        scene = self.cost.scene(obs)
        rank = self.cost.score(xi, residual, scene)  # (K,) J
        return choose_plan(obs, xi, residual, rank, scene, self.cost, timings, t0, t_total,
                           command_of=lambda c: crowdsurfer_command(c, obs, self.config.command))


@register_planner("crowdsurfer")
def crowdsurfer(config: CrowdSurferConfig | None = None, **overrides) -> CrowdSurferPlanner:
    """The CrowdSurfer baseline; keyword fields override the (given or default) config."""
    return CrowdSurferPlanner(replace(config or CrowdSurferConfig(), **overrides))


def _unavailable() -> str | None:
    """Why `crowdsurfer` cannot be built with its defaults (no shipped weights), or None; the benchmark skips it
    with this note unless its config names a checkpoint."""
    if (SHIPPED_CROWDSURFER / "model.safetensors").exists():
        return None
    return "the package ships no CrowdSurfer weights yet (train them with `crowdfm train-crowdsurfer`, then checkpoint=DIR)"


crowdsurfer.config_type = CrowdSurferConfig  # the runner overrides fields of it when the default cannot be built
crowdsurfer.unavailable = _unavailable
