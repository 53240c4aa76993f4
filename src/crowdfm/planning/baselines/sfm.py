"""Planner "sfm": the robot as a social-force agent (Helbing and Molnar, "Social force model for pedestrian
dynamics", Phys. Rev. E 1995), on the ego-frame observation.

The acceleration on the robot (at position x with velocity u; x = 0, u = obs.velocity now) is
    f = (v_max e_goal - u) / tau                                    desired force towards the subgoal
      + sum_peds  w(phi) * (A_ped / B_ped) exp(-(b - r) / B_ped) grad b   elliptical repulsion (HM95)
      + sum_points A_obs exp(-(d - r_robot) / B_obs) n              repulsion from the point cloud
where for a pedestrian at relative position p (robot minus pedestrian) moving with velocity u_p,
    2 b = sqrt((|p| + |p - u_p dt_ped|)^2 - |u_p dt_ped|^2)
is the semi-minor axis of the ellipse through the robot with foci at the pedestrian and at where it will be
after `dt_ped` (so people repel more along their direction of motion), r = robot + pedestrian radius, and
    w(phi) = lam + (1 - lam) (1 + cos phi) / 2
weights people in the robot's desired direction of travel (phi: angle between e_goal and the pedestrian)
more than those behind it (Helbing, Farkas and Vicsek 2000's anisotropy). The desired velocity is
u + f * steer.turn_time (capped at v_max): with the steering law omega = heading error / turn_time this turns
a lateral force f_y into omega ~ f_y / v, the unicycle's exact lateral acceleration. The plan's trajectory is
the robot driven this way for the whole horizon, with the pedestrians moving at constant velocity.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.baselines.common import (
    SteeringPlanner,
    SteerConfig, check_positive, dynamic_window, pursuit_path, steer, turned, velocity_plan,
)
from crowdfm.robot import RobotSpec


@dataclass(frozen=True)
class SFMConfig:
    """Social force model settings (defaults after Helbing and Molnar 1995, scaled to a 0.3 m robot)."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    """robot radius, speed and acceleration limits"""
    steer: SteerConfig = field(default_factory=SteerConfig)
    """how the desired velocity becomes (v, omega)"""
    dt: float = 0.1
    """control period in seconds"""
    tau: float = 0.5
    """relaxation time in seconds of the desired force towards the subgoal"""
    ped_strength: float = 2.1
    """A_ped: pedestrian repulsion potential in m^2/s^2 (HM95's V0)"""
    ped_range: float = 0.3
    """B_ped: pedestrian repulsion range in m (HM95's sigma)"""
    ped_step: float = 2.0
    """dt_ped: seconds of pedestrian motion that stretch the repulsive ellipse (HM95's Delta t)"""
    ped_radius: float = 0.25
    """pedestrian body radius in m"""
    anisotropy: float = 0.35
    """lam in [0, 1]: weight of pedestrians straight behind the desired direction (1 = isotropic)"""
    obstacle_strength: float = 1.0
    """A_obs: repulsion in m/s^2 of one point-cloud point at contact"""
    obstacle_range: float = 0.3
    """B_obs: point repulsion range in m"""
    symmetry_bias: float = 0.01
    """rad the desired direction is turned right, so that an obstacle dead ahead is not a symmetric trap"""

    def __post_init__(self):
        check_positive("SFMConfig", dt=self.dt, tau=self.tau, ped_strength=self.ped_strength, ped_range=self.ped_range,
                       ped_step=self.ped_step, ped_radius=self.ped_radius, obstacle_strength=self.obstacle_strength,
                       obstacle_range=self.obstacle_range)
        if not (np.isfinite(self.symmetry_bias) and abs(self.symmetry_bias) < 0.5):
            raise ConfigError(f"SFMConfig.symmetry_bias must be a small angle (|x| < 0.5 rad), got {self.symmetry_bias!r}")
        if not (0.0 <= self.anisotropy <= 1.0):
            raise ConfigError(f"SFMConfig.anisotropy must lie in [0, 1], got {self.anisotropy!r}")


def ellipse(rel: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """HM95's b (M,) and its gradient d b / d rel (M, 2) for relative positions rel (M, 2) (robot minus
    pedestrian) and pedestrian steps u_p dt_ped (M, 2). Closed form:
    2 b = sqrt((|p| + |p - s|)^2 - |s|^2),  grad b = (|p| + |p - s|) / (4 b) * (p / |p| + (p - s) / |p - s|)."""
    ahead = rel - step
    n1 = np.sqrt((rel**2).sum(1))
    n2 = np.sqrt((ahead**2).sum(1))
    total = n1 + n2
    b = 0.5 * np.sqrt(np.maximum(total**2 - (step**2).sum(1), 0.0))
    unit_sum = rel / np.maximum(n1, 1e-9)[:, None] + ahead / np.maximum(n2, 1e-9)[:, None]
    return b, (total / np.maximum(4.0 * b, 1e-9))[:, None] * unit_sum


def social_force(
    position: np.ndarray, velocity: np.ndarray, e_goal: np.ndarray, peds: np.ndarray, points: np.ndarray, cfg: SFMConfig
) -> np.ndarray:
    """The total force (2,) in m/s^2 on the robot at `position` (2,) moving with `velocity` (2,) that wants to
    go in the unit direction `e_goal` (2,), among pedestrians peds (M, 4) (x, y, vx, vy) and points (S, 2),
    all in one frame."""
    robot = cfg.robot
    force = (robot.v_max * e_goal - velocity) / cfg.tau

    if len(peds):
        rel = position - peds[:, :2]  # (M, 2) robot minus pedestrian
        step = peds[:, 2:] * cfg.ped_step  # (M, 2)
        b, grad_b = ellipse(rel, step)
        magnitude = cfg.ped_strength / cfg.ped_range * np.exp(-(b - robot.radius - cfg.ped_radius) / cfg.ped_range)
        cos_phi = -rel @ e_goal / np.maximum(np.sqrt((rel**2).sum(1)), 1e-9)
        weight = cfg.anisotropy + (1.0 - cfg.anisotropy) * (1.0 + cos_phi) / 2.0
        force += (weight * magnitude) @ grad_b

    if len(points):
        away = position - points  # (S, 2)
        dist = np.sqrt((away**2).sum(1))
        magnitude = cfg.obstacle_strength * np.exp(-(dist - robot.radius) / cfg.obstacle_range)
        force += (magnitude / np.maximum(dist, 1e-9)) @ away
    return force


@register_planner("sfm")
class SFMPlanner(SteeringPlanner):
    name = "sfm"
    config_type = SFMConfig

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        cfg = self.config
        obs = obs.sanitized()
        # the subgoal slides along the global path as the robot moves: its direction is what the robot follows
        e_goal = turned(obs.heading.astype(np.float64), -cfg.symmetry_bias)
        peds = obs.peds[obs.peds_mask].astype(np.float64)  # (M, 4)
        points = obs.points[obs.points_mask].astype(np.float64)  # (S, 2)

        def desired_at(position: np.ndarray, velocity: np.ndarray, t: float) -> np.ndarray:
            """The SFM's desired velocity (2,) at a point of the rollout (pedestrians at constant velocity)."""
            moved = np.concatenate([peds[:, :2] + t * peds[:, 2:], peds[:, 2:]], axis=1)
            desired = velocity + social_force(position, velocity, e_goal, moved, points, cfg) * cfg.steer.turn_time
            speed = math.hypot(desired[0], desired[1])
            return desired * (cfg.robot.v_max / speed) if speed > cfg.robot.v_max else desired

        v0 = float(obs.velocity[0])
        desired = desired_at(np.zeros(2), np.array([v0, 0.0]), 0.0)  # (2,)
        command = steer(desired, dynamic_window(v0, self._omega, cfg.robot, cfg.dt), cfg.steer, cfg.robot)
        path = pursuit_path(desired_at, v0, self._omega, cfg.steer, cfg.robot, cfg.dt, self.basis.times)  # (N, 2)
        self._omega = command[1]
        info = {"desired_velocity": desired}
        return velocity_plan(path, command, self.basis, obs, cfg.robot,
                             timings={"total": (time.perf_counter() - start) * 1e3}, info=info)
