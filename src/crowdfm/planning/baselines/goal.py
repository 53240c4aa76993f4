"""Planner "goal": drive straight at the subgoal, no avoidance at all. The floor every other planner must beat.

It turns towards the subgoal and drives at full speed once roughly aligned (`SteerConfig`), within the
robot's dynamic window. It ignores the point cloud and the pedestrians, so it is always "safe" by its own lights.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.baselines.common import SteeringPlanner, SteerConfig, check_positive, dynamic_window, pursuit_path, steer, velocity_plan
from crowdfm.robot import RobotSpec


@dataclass(frozen=True)
class GoalConfig:
    """Go-to-goal planner settings."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    """robot speed and acceleration limits"""
    steer: SteerConfig = field(default_factory=SteerConfig)
    """how the direction to the subgoal becomes (v, omega)"""
    dt: float = 0.1
    """control period in seconds"""

    def __post_init__(self):
        check_positive("GoalConfig", dt=self.dt)


@register_planner("goal")
class GoalPlanner(SteeringPlanner):
    name = "goal"
    config_type = GoalConfig

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        cfg = self.config
        obs = obs.sanitized()
        desired = obs.heading.astype(np.float64) * cfg.robot.v_max  # (2,)
        v0 = float(obs.velocity[0])
        command = steer(desired, dynamic_window(v0, self._omega, cfg.robot, cfg.dt), cfg.steer, cfg.robot)
        path = pursuit_path(lambda *_: desired, v0, self._omega, cfg.steer, cfg.robot, cfg.dt, self.basis.times)  # (N, 2)
        self._omega = command[1]
        return velocity_plan(path, command, self.basis, obs, cfg.robot,
                             timings={"total": (time.perf_counter() - start) * 1e3})
