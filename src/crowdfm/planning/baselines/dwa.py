"""Planner "dwa": the dynamic window approach (Fox, Burgard and Thrun, "The dynamic window approach to
collision avoidance", IEEE RAM 1997), on the ego-frame observation.

One cycle:
1. the window: the (v, omega) reachable within one control step from the current v (obs.velocity[0]) and
   the last commanded omega, sampled on a `num_v` x `num_omega` grid;
2. every arc checked against the point cloud as a path (its curve traced for v_max * sim_time metres: how far
   a static obstacle is along the curve does not depend on the speed, as in Fox et al.'s dist(v, omega)) and
   against the pedestrians predicted at constant velocity in time (the arc driven at v for sim_time
   seconds); closed form, all arcs x samples x obstacles at once;
3. admissible arcs: the robot can still stop before the first contact (clearance below robot radius plus
   margin), with one control step of reaction: v dt + v^2 / (2 a_max) <= the distance driven to contact.
   An arc that starts inside the margin (near a wall) only counts contact when it gets closer than it
   already is, so the robot can back off;
4. cost = w_heading * |heading error to the subgoal after heading_time| / pi
        + w_clearance * (1 - s) / 2
        + w_velocity * (1 - v / v_max),
   each term in [0, 1]. s in [-1, 1] is the worse of the static and the pedestrian score: for an arc that
   never touches, min(clearance, clearance_max) / clearance_max (how far it stays away); for one that
   touches, the fraction of the checked distance / time before contact minus 1 (how late it touches).
   The cheapest admissible arc wins. No admissible arc: the braking path (info["feasible"] False).

Weights: heading (1.0) so that in open space the robot turns to the subgoal; clearance (0.8, saturating at
1.5 m) prefers arcs that keep ~1 m from people and walls without letting far obstacles matter; the velocity
term (0.3) breaks ties towards speed. Checked in closed loop in tests/planning/test_baselines.py (pillar,
crossing pedestrian).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.baselines.common import arc_poses, braking_path, check_positive, dynamic_window, velocity_plan, wrap_angle
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis


@dataclass(frozen=True)
class DWAConfig:
    """Dynamic window approach settings."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    """robot radius, speed and acceleration limits"""
    dt: float = 0.1
    """control period in seconds (the window is what one period can reach)"""
    num_v: int = 6
    """samples of the linear velocity across the window"""
    num_omega: int = 15
    """samples of the turn rate across the window"""
    sim_time: float = 2.5
    """seconds each arc is rolled out for collision checking and scoring"""
    sim_step: float = 0.1
    """time step of the rollout in seconds"""
    heading_time: float = 1.0
    """seconds along the arc at which the heading to the subgoal is scored"""
    ped_radius: float = 0.25
    """pedestrian body radius in m"""
    margin: float = 0.1
    """extra clearance in m on top of the body radii below which an arc counts as colliding"""
    clearance_max: float = 1.5
    """clearance in m beyond which the clearance term no longer rewards distance"""
    w_heading: float = 1.0
    """weight of the heading-to-subgoal term"""
    w_clearance: float = 0.8
    """weight of the clearance term"""
    w_velocity: float = 0.3
    """weight of the speed term"""

    def __post_init__(self):
        check_positive("DWAConfig", dt=self.dt, sim_time=self.sim_time, sim_step=self.sim_step,
                       heading_time=self.heading_time, ped_radius=self.ped_radius, clearance_max=self.clearance_max)
        for name in ("num_v", "num_omega"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 2):
                raise ConfigError(f"DWAConfig.{name} must be an integer >= 2, got {value!r}")
        for name in ("margin", "w_heading", "w_clearance", "w_velocity"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"DWAConfig.{name} must be a non-negative finite number, got {value!r}")
        for name in ("sim_step", "heading_time"):
            if getattr(self, name) > self.sim_time:
                raise ConfigError(f"DWAConfig.{name} must not exceed sim_time={self.sim_time}, got {getattr(self, name)!r}")


def distance_to_points(positions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (A, T) from each position (A, T, 2) to the nearest of the points (S, 2); +inf when S = 0."""
    if not len(points):
        return np.full(positions.shape[:2], np.inf)
    flat = positions.reshape(-1, 2)  # (A*T, 2)
    d2 = (flat**2).sum(1)[:, None] - 2.0 * flat @ points.T + (points**2).sum(1)[None, :]  # (A*T, S)
    return np.sqrt(np.maximum(d2.min(axis=1), 0.0)).reshape(positions.shape[:2])


def distance_to_peds(positions: np.ndarray, peds_at: np.ndarray) -> np.ndarray:
    """Distance (A, T) from each position (A, T, 2) to the nearest pedestrian centre at the same time,
    peds_at (T, M, 2); +inf when M = 0."""
    if not peds_at.shape[1]:
        return np.full(positions.shape[:2], np.inf)
    d2 = ((positions[:, :, None, :] - peds_at[None]) ** 2).sum(axis=-1)  # (A, T, M)
    return np.sqrt(d2.min(axis=2))


def first_contact(clearance: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """The first sample value (A,) (time or distance, samples (T,) with samples[0] = 0) at which the clearance
    (A, T) drops below min(0, its value at the start); +inf for arcs that never do."""
    contact = clearance[:, 1:] < np.minimum(0.0, clearance[:, :1]) - 1e-9  # (A, T-1)
    return np.where(contact.any(axis=1), samples[1:][contact.argmax(axis=1)], np.inf)


def clearance_score(clearance: np.ndarray, contact: np.ndarray, horizon: float, clearance_max: float) -> np.ndarray:
    """s (A,) in [-1, 1]: min clearance / clearance_max (clipped) without contact, contact / horizon - 1 with."""
    kept = np.clip(clearance.min(axis=1), 0.0, clearance_max) / clearance_max
    return np.where(np.isfinite(contact), np.minimum(contact, horizon) / horizon - 1.0, kept)


@register_planner("dwa")
class DWAPlanner:
    name = "dwa"

    def __init__(self, config: DWAConfig | None = None, basis: BernsteinBasis = DEFAULT_BASIS):
        self.config = config or DWAConfig()
        self.basis = basis
        cfg = self.config
        self._times = np.arange(0, int(round(cfg.sim_time / cfg.sim_step)) + 1) * cfg.sim_step  # (T,) from 0
        self._heading_index = int(np.argmin(np.abs(self._times - cfg.heading_time)))
        self.reset()

    def reset(self) -> None:
        self._omega = 0.0  # last commanded turn rate (the observation carries only the linear velocity)

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        cfg, robot = self.config, self.config.robot
        obs = obs.sanitized()
        v0 = float(np.clip(obs.velocity[0], 0.0, robot.v_max))
        v_lo, v_hi, w_lo, w_hi = dynamic_window(v0, self._omega, robot, cfg.dt)
        vv, ww = np.meshgrid(np.linspace(v_lo, v_hi, cfg.num_v), np.linspace(w_lo, w_hi, cfg.num_omega), indexing="ij")
        v, omega = vv.ravel(), ww.ravel()  # (A,) the sampled window
        moving = v > 1e-9

        # static: the arcs' curves traced at v_max (a turn in place stays at the origin)
        length = robot.v_max * cfg.sim_time
        distances = self._times * robot.v_max  # (T,) arc length at each sample
        curve_omega = np.where(moving, omega * robot.v_max / np.where(moving, v, 1.0), 0.0)
        curves, _ = arc_poses(np.where(moving, robot.v_max, 0.0), curve_omega, self._times)  # (A, T, 2)
        points = obs.points[obs.points_mask].astype(np.float64)  # (S, 2)
        reach = length + robot.radius + cfg.margin + cfg.clearance_max
        points = points[np.einsum("sd,sd->s", points, points) <= reach**2]
        static = distance_to_points(curves, points) - robot.radius - cfg.margin  # (A, T)
        static_contact = first_contact(static, distances)  # (A,) metres along the curve

        # pedestrians: the arcs driven in time
        positions, headings = arc_poses(v, omega, self._times)  # (A, T, 2), (A, T)
        peds = obs.peds[obs.peds_mask].astype(np.float64)  # (M, 4)
        peds_at = peds[None, :, :2] + self._times[:, None, None] * peds[None, :, 2:]  # (T, M, 2)
        dynamic = distance_to_peds(positions, peds_at) - robot.radius - cfg.ped_radius - cfg.margin  # (A, T)
        ped_contact = first_contact(dynamic, self._times)  # (A,) seconds

        # admissible: able to stop before the first contact (a turn in place: no pedestrian within one step)
        free = np.minimum(static_contact, np.where(np.isfinite(ped_contact), v * np.minimum(ped_contact, 1e9), np.inf))
        admissible = np.where(moving, v * cfg.dt + v**2 / (2 * robot.a_max) <= free - 1e-9, ped_contact > cfg.dt)

        # cost terms, each in [0, 1]
        k = self._heading_index
        bearing = np.arctan2(obs.subgoal[1] - positions[:, k, 1], obs.subgoal[0] - positions[:, k, 0])
        heading_cost = np.abs(wrap_angle(bearing - headings[:, k])) / np.pi
        score = np.minimum(clearance_score(static, static_contact, length, cfg.clearance_max),
                           clearance_score(dynamic, ped_contact, cfg.sim_time, cfg.clearance_max))
        velocity_cost = 1.0 - v / robot.v_max
        cost = cfg.w_heading * heading_cost + cfg.w_clearance * (1.0 - score) / 2.0 + cfg.w_velocity * velocity_cost
        cost = np.where(admissible, cost, np.inf)  # (A,)

        long_arcs = arc_poses(v, omega, self.basis.times)[0]  # (A, N, 2) the arcs over the plan horizon
        candidates = self.basis.fit(long_arcs)  # (A, 2, n+1)
        extra = dict(candidates=candidates, costs=cost, info={"num_admissible": int(admissible.sum())})
        if not admissible.any():
            self._omega = float(np.clip(0.0, w_lo, w_hi))  # the controller brakes; the robot slows its turn too
            path = braking_path(v0, robot, self.basis.times)
            return velocity_plan(path, None, self.basis, obs, robot, feasible=False, timings={"total": _ms(start)}, **extra)
        best = int(np.argmin(cost))
        self._omega = float(omega[best])
        return velocity_plan(
            long_arcs[best], (float(v[best]), float(omega[best])), self.basis, obs, robot, chosen=best,
            timings={"total": _ms(start)}, **extra
        )


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3
