"""Planner "drl-vo": DRL-VO (Xie & Dames, T-RO 2023), a PPO policy over pedestrian kinematic maps, a LiDAR history
and a pure-pursuit subgoal (`crowdfm.planning.drl_vo_inputs`), trained by `crowdfm train-drl-vo`.

It chooses velocities, not trajectories: each cycle's `Plan.command` is the policy's (v, omega) and the
controller applies it (`Controller`'s "command" case, clipped to the robot's limits); `Plan.coeffs` is the arc
that command drives, and `Plan.safe` is the one definition (`plan_safety` of that arc) as for every velocity
baseline, so the controller brakes where any planner's plan would be braked. The training environment runs the
same controller, so the policy learned with that brake in the loop.

Per cycle (DRL-VO's `drl_vo_inference.py`), at 20 Hz (`control_dt`: the runner steps the world at that rate):
1. the observation from the raw sensors the runner hands `sense()` (without them, from the `Observation`:
   `RawSensors.from_observation`, approximate; `Plan.info["inputs"]` says which);
2. the subgoal within `goal_margin` (0.9 m): stop;
3. the minimum of the central 360 of the 720 beams (zeros ignored) <= `obstacle_margin` (0.4 m): v = 0,
   omega = `turn_rate` (0.7 rad/s);
4. else the policy's action a, *sampled* from its Gaussian (DRL-VO calls `model.predict` without
   `deterministic=True`) with this planner's own seeded generator (re-seeded by `reset`), clipped to [-1, 1]:
   v = (a0 + 1) / 2 * max_speed, omega = (a1 + 1) / 2 * 2 omega_max - omega_max. `max_speed` is 0.5 m/s as
   DRL-VO trained (its authors' fork ran the same policy at 1.0 at inference).

Weights: `checkpoint` (a folder of `save_actor`), else the package's `weights/drl_vo/` when it ships one; neither
is a CheckpointError that says how to train them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.baselines.common import arc_poses, check_positive, velocity_plan
from crowdfm.planning.drl_vo_inputs import BEAMS, DrlVoInputs
from crowdfm.robot import RobotSpec
from crowdfm.sensors import RawSensors
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

CONTROL_DT = 0.05
"""DRL-VO's control period, s (20 Hz)"""
CENTRAL = slice(BEAMS // 4, 3 * BEAMS // 4)
"""the central 360 of the 720 beams (90 degrees), DRL-VO's scan[-540:-180]"""


def shipped_weights() -> Path:
    from crowdfm.paths import WEIGHTS_DIR

    return WEIGHTS_DIR / "drl_vo"


@dataclass(frozen=True)
class DrlVoConfig:
    """DRL-VO planner settings."""

    checkpoint: str | None = None
    """policy folder (model.safetensors + config.json from `crowdfm train-drl-vo`); None: the shipped weights"""
    max_speed: float = 0.5
    """v = (a0 + 1) / 2 * max_speed, m/s (DRL-VO: 0.5; its authors' fork: 1.0)"""
    omega_max: float = 2.0
    """omega = a1 * omega_max, rad/s (DRL-VO: 2; the robot's own limit clips it)"""
    goal_margin: float = 0.9
    """stop when the subgoal is this close, m"""
    obstacle_margin: float = 0.4
    """rotate in place when the central 90 degrees of the scan read this close, m"""
    turn_rate: float = 0.7
    """the rotate-in-place command, rad/s"""
    deterministic: bool = False
    """use the policy's mean action (DRL-VO samples)"""
    seed: int = 0
    """seed of the action sampler, re-seeded at every `reset`"""
    robot: RobotSpec = field(default_factory=RobotSpec)
    """the robot (the safety check of the commanded arc)"""

    def __post_init__(self):
        check_positive("DrlVoConfig", max_speed=self.max_speed, omega_max=self.omega_max, goal_margin=self.goal_margin,
                       obstacle_margin=self.obstacle_margin)
        if not (isinstance(self.turn_rate, (int, float)) and np.isfinite(self.turn_rate)):
            raise ConfigError(f"DrlVoConfig.turn_rate must be a finite number, got {self.turn_rate!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"DrlVoConfig.seed must be an integer >= 0, got {self.seed!r}")


def action_to_command(action, max_speed: float, omega_max: float) -> tuple[float, float]:
    """DRL-VO's map of an action in [-1, 1]^2 (clipped first) to (v in [0, max_speed], omega in [-omega_max, omega_max])."""
    a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
    return float((a[0] + 1.0) / 2.0 * max_speed), float((a[1] + 1.0) / 2.0 * 2.0 * omega_max - omega_max)


def rule_command(scan: np.ndarray, subgoal: np.ndarray, config: DrlVoConfig) -> tuple[str, tuple[float, float]] | None:
    """DRL-VO's inference rules on the latest central scan (720,) (0 = no return) and subgoal (2,): ("goal",
    (0, 0)) within goal_margin of the subgoal, ("obstacle", (0, turn_rate)) when the central 360 beams' nearest
    nonzero reading is <= obstacle_margin, else None (the policy decides)."""
    if float(np.hypot(*subgoal)) <= config.goal_margin:
        return "goal", (0.0, 0.0)
    central = scan[CENTRAL]
    central = central[central != 0]
    if central.size and float(central.min()) <= config.obstacle_margin:
        return "obstacle", (0.0, float(config.turn_rate))
    return None


@register_planner("drl-vo")
class DrlVoPlanner:
    name = "drl-vo"
    config_type = DrlVoConfig
    control_dt = CONTROL_DT
    """the runner steps the world at this period for this planner (DRL-VO runs at 20 Hz)"""

    @staticmethod
    def unavailable() -> str | None:
        """Why the planner cannot be built with its defaults (no shipped policy), or None; the benchmark skips it
        with this note unless its config names a checkpoint."""
        if (shipped_weights() / "model.safetensors").is_file():
            return None
        return "the package ships no DRL-VO policy yet (train one with `crowdfm train-drl-vo`, then checkpoint=DIR/policy)"

    def __init__(self, config: DrlVoConfig | None = None, basis: BernsteinBasis | None = None):
        from crowdfm.models.drl_vo import load_actor

        self.config = config or DrlVoConfig()
        self.basis = basis or DEFAULT_BASIS
        directory = Path(self.config.checkpoint) if self.config.checkpoint else shipped_weights()
        if not (directory / "model.safetensors").is_file():
            where = f"checkpoint {directory}" if self.config.checkpoint else f"the package ({directory})"
            raise CheckpointError(f"no DRL-VO policy in {where}: train one with `crowdfm train-drl-vo --out DIR` and pass "
                              "--planner-config checkpoint=DIR/policy")
        self.actor = load_actor(directory)
        self.inputs = DrlVoInputs()
        self.reset()

    def reset(self) -> None:
        self.inputs.reset()
        self._sensors: RawSensors | None = None
        self._rng = np.random.default_rng(self.config.seed)

    def sense(self, sensors: RawSensors) -> None:
        """The raw sensor frame of the coming `plan` call (the runner calls this before each `plan`)."""
        self._sensors = sensors

    def act(self, x: np.ndarray) -> np.ndarray:
        """The action (2,) in [-1, 1]^2 for an observation vector (19202,): the policy's Gaussian sampled with this
        planner's generator (its mean with `deterministic`), clipped."""
        import torch

        with torch.no_grad():
            mean, std = self.actor(torch.as_tensor(x, dtype=torch.float32)[None])  # (1, 2) each
        mean, std = mean[0].double().numpy(), std[0].double().numpy()
        a = mean if self.config.deterministic else mean + std * self._rng.standard_normal(2)
        return np.clip(a, -1.0, 1.0)

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        cfg = self.config
        obs = obs.sanitized()
        sensors, source = self._sensors, "raw"
        self._sensors = None
        if sensors is None:
            sensors, source = RawSensors.from_observation(obs), "observation"
        x = self.inputs.observe(sensors)  # (19202,)
        rule = rule_command(self.inputs.last_scan, self.inputs.last_subgoal, cfg)
        if rule is None:
            reason, command = "policy", action_to_command(self.act(x), cfg.max_speed, cfg.omega_max)
        else:
            reason, command = rule
        path = arc_poses(np.array([command[0]]), np.array([command[1]]), self.basis.times)[0][0]  # (N, 2)
        return velocity_plan(path, command, self.basis, obs, cfg.robot,
                             info={"reason": reason, "inputs": source},
                             timings={"total": (time.perf_counter() - start) * 1e3})
