"""Planner "orca": Optimal Reciprocal Collision Avoidance (van den Berg, Guy, Lin and Manocha, "Reciprocal
n-body collision avoidance", ISRR 2011), on the ego-frame observation.

Our own implementation, a numpy port of RVO2's Agent::computeNewVelocity and linearProgram1/2/3
(github.com/snape/RVO2, Apache-2.0). The Python bindings were checked here (December 2025): `rvo2`, `pyrvo2` and
`python-rvo2` are not on PyPI (Python-RVO2 is installed from its git repository only); `pyrvo` 0.4.3 installs
and runs, but is an alpha single-maintainer wrapper that declares a dependency on the `ir-sim` simulator,
puts libRVO into the environment's lib64/ and include/, and cannot remove obstacles, so every cycle would
have to build a new simulator with each LiDAR point as a polygon and a robot agent that is also a neighbour
of itself: unfit for a per-cycle planner that only wants one agent's velocity.

One cycle:
1. one ORCA half-plane per tracked pedestrian (reciprocal: the robot takes `responsibility` = 0.5 of the
   avoidance, time horizon `time_horizon`), and one per LiDAR point within reach, as a static obstacle of
   radius 0 (responsibility 1, horizon `static_time_horizon`);
2. the velocity closest to the preferred one (towards the subgoal at v_max) inside all half-planes and the
   speed disc (incremental 2D LP, `linear_program2`); when the half-planes leave nothing, the velocity that
   violates the pedestrian half-planes least while keeping the static ones (`linear_program3`);
3. the holonomic velocity becomes (v, omega) by `steer`. A braking path (info["feasible"] False) only when even
   the static half-planes cannot be met (the robot is already inside an obstacle's radius).

Half-plane convention (RVO2's Line): a point p on the line and a unit direction d; the admissible
velocities lie on its left: det(d, p - v) <= 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.baselines.common import (
    SteeringPlanner,
    SteerConfig, braking_path, check_positive, dynamic_window, pursuit_path, steer, turned, velocity_plan,
)
from crowdfm.robot import RobotSpec

EPS = 1e-5  # RVO_EPSILON


@dataclass(frozen=True)
class ORCAConfig:
    """ORCA settings."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    """robot radius, speed and acceleration limits"""
    steer: SteerConfig = field(default_factory=SteerConfig)
    """how the ORCA velocity becomes (v, omega)"""
    dt: float = 0.1
    """control period in seconds (also ORCA's time step for agents already overlapping)"""
    time_horizon: float = 2.5
    """seconds ahead within which collisions with pedestrians are avoided"""
    static_time_horizon: float = 1.0
    """seconds ahead within which collisions with point-cloud points are avoided"""
    ped_radius: float = 0.25
    """pedestrian body radius in m"""
    margin: float = 0.1
    """extra radius in m added to the robot for pedestrians and points"""
    responsibility: float = 0.5
    """share of the avoidance the robot takes towards pedestrians (0.5 = reciprocal, 1 = they ignore us)"""
    symmetry_bias: float = 0.01
    """rad the preferred direction is turned right, so that an obstacle dead ahead cannot deadlock the robot
    by symmetry (RVO2's examples perturb the preferred velocity at random instead)"""

    def __post_init__(self):
        check_positive("ORCAConfig", dt=self.dt, time_horizon=self.time_horizon,
                       static_time_horizon=self.static_time_horizon, ped_radius=self.ped_radius)
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ConfigError(f"ORCAConfig.margin must be a non-negative finite number, got {self.margin!r}")
        if not (np.isfinite(self.symmetry_bias) and abs(self.symmetry_bias) < 0.5):
            raise ConfigError(f"ORCAConfig.symmetry_bias must be a small angle (|x| < 0.5 rad), got {self.symmetry_bias!r}")
        if not (0.0 < self.responsibility <= 1.0):
            raise ConfigError(f"ORCAConfig.responsibility must lie in (0, 1], got {self.responsibility!r}")


def _det(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2D cross product of (..., 2) arrays: (...,)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def orca_halfplanes(
    velocity: np.ndarray, rel_pos: np.ndarray, rel_vel: np.ndarray, radius: np.ndarray, time_horizon: float,
    dt: float, responsibility: float,
) -> tuple[np.ndarray, np.ndarray]:
    """ORCA half-planes of one agent with velocity `velocity` (2,) against K neighbours (RVO2's agent case).

    rel_pos (K, 2): neighbour minus agent position; rel_vel (K, 2): agent minus neighbour velocity;
    radius (K,): combined radii. Returns points (K, 2) and unit directions (K, 2) (admissible on the left)."""
    inv_tau = 1.0 / time_horizon
    dist_sq = (rel_pos**2).sum(1)
    r_sq = radius**2
    # not colliding: w from the cut-off circle's centre; colliding: from the circle reached within one dt
    apart = dist_sq > r_sq
    w = rel_vel - np.where(apart, inv_tau, 1.0 / dt)[:, None] * rel_pos  # (K, 2)
    w_len_sq = (w**2).sum(1)
    dot1 = (w * rel_pos).sum(1)
    on_circle = ~apart | ((dot1 < 0.0) & (dot1**2 > r_sq * w_len_sq))
    w_len = np.sqrt(np.maximum(w_len_sq, 1e-18))
    unit_w = w / w_len[:, None]
    circle_dir = np.stack([unit_w[:, 1], -unit_w[:, 0]], axis=1)
    circle_u = ((radius * np.where(apart, inv_tau, 1.0 / dt)) - w_len)[:, None] * unit_w
    # legs of the cone: left when w is on the left of rel_pos
    leg = np.sqrt(np.maximum(dist_sq - r_sq, 0.0))
    x, y = rel_pos[:, 0], rel_pos[:, 1]
    left = np.stack([x * leg - y * radius, x * radius + y * leg], axis=1)
    right = -np.stack([x * leg + y * radius, -x * radius + y * leg], axis=1)
    leg_dir = np.where((_det(rel_pos, w) > 0.0)[:, None], left, right) / np.maximum(dist_sq, 1e-18)[:, None]
    leg_u = (rel_vel * leg_dir).sum(1)[:, None] * leg_dir - rel_vel
    direction = np.where(on_circle[:, None], circle_dir, leg_dir)
    u = np.where(on_circle[:, None], circle_u, leg_u)
    return velocity[None, :] + responsibility * u, direction


def linear_program1(points, dirs, line_no: int, radius: float, opt: np.ndarray, direction_opt: bool) -> np.ndarray | None:
    """The best velocity on line `line_no` within the disc and the half-planes before it, or None (RVO2)."""
    p, d = points[line_no], dirs[line_no]
    dot = p @ d
    disc = dot**2 + radius**2 - p @ p
    if disc < 0.0:
        return None  # the speed disc misses the line
    t_left, t_right = -dot - np.sqrt(disc), -dot + np.sqrt(disc)
    denom = _det(d, dirs[:line_no])  # (line_no,)
    numer = _det(dirs[:line_no], p - points[:line_no])
    parallel = np.abs(denom) <= EPS
    if np.any(parallel & (numer < 0.0)):
        return None  # an earlier half-plane, parallel to this line, excludes it entirely
    t = numer[~parallel] / denom[~parallel]
    towards = denom[~parallel] >= 0.0
    if towards.any():
        t_right = min(t_right, t[towards].min())
    if (~towards).any():
        t_left = max(t_left, t[~towards].max())
    if t_left > t_right:
        return None
    if direction_opt:
        return p + (t_right if opt @ d > 0.0 else t_left) * d
    return p + np.clip(d @ (opt - p), t_left, t_right) * d


def linear_program2(points, dirs, radius: float, opt: np.ndarray, direction_opt: bool = False) -> tuple[int, np.ndarray]:
    """Velocity closest to `opt` (or furthest along it, `direction_opt`) in the disc of `radius` and all the
    half-planes: (number of half-planes satisfied before failing = len when feasible, velocity) (RVO2)."""
    if direction_opt:
        result = opt * radius
    elif opt @ opt > radius**2:
        result = opt / np.linalg.norm(opt) * radius
    else:
        result = opt.copy()
    for i in range(len(points)):
        if _det(dirs[i], points[i] - result) > 0.0:  # result violates half-plane i
            new = linear_program1(points, dirs, i, radius, opt, direction_opt)
            if new is None:
                return i, result
            result = new
    return len(points), result


def linear_program3(points, dirs, num_static: int, begin: int, radius: float, result: np.ndarray) -> np.ndarray:
    """RVO2's fallback when linear_program2 fails at `begin`: keep the first `num_static` half-planes hard and
    minimise the largest violation of the others (a 2D LP in the projected half-planes)."""
    distance = 0.0
    for i in range(begin, len(points)):
        if _det(dirs[i], points[i] - result) <= distance:
            continue
        j = np.arange(num_static, i)
        det = _det(dirs[i], dirs[j])
        parallel = np.abs(det) <= EPS
        keep = ~parallel | ((dirs[j] @ dirs[i]) <= 0.0)  # parallel and same direction: redundant
        j, det, parallel = j[keep], det[keep], parallel[keep]
        along = _det(dirs[j], points[i] - points[j]) / np.where(parallel, 1.0, det)
        proj_points = np.where(parallel[:, None], 0.5 * (points[i] + points[j]), points[i] + along[:, None] * dirs[i])
        proj_dirs = dirs[j] - dirs[i]
        proj_dirs /= np.linalg.norm(proj_dirs, axis=1, keepdims=True)
        proj_points = np.concatenate([points[:num_static], proj_points])
        proj_dirs = np.concatenate([dirs[:num_static], proj_dirs])
        count, new = linear_program2(proj_points, proj_dirs, radius, np.array([-dirs[i, 1], dirs[i, 0]]), True)
        if count == len(proj_points):  # otherwise keep the previous result (RVO2: "should in principle not happen")
            result = new
        distance = _det(dirs[i], points[i] - result)
    return result


def orca_velocity(obs: Observation, cfg: ORCAConfig) -> tuple[np.ndarray, np.ndarray, bool, dict]:
    """(velocity (2,), preferred (2,), static constraints met, info) for a sanitized observation."""
    robot = cfg.robot
    velocity = np.array([float(obs.velocity[0]), 0.0])  # a unicycle moves along its heading
    preferred = turned(obs.heading.astype(np.float64), -cfg.symmetry_bias) * robot.v_max
    # static points within RVO2's obstacle range (time horizon x max speed + radius), nearest first
    points = obs.points[obs.points_mask].astype(np.float64)
    dist = np.linalg.norm(points, axis=1)
    near = np.argsort(dist)[: np.count_nonzero(dist <= cfg.static_time_horizon * robot.v_max + robot.radius + cfg.margin)]
    peds = obs.peds[obs.peds_mask].astype(np.float64)
    static_p, static_d = orca_halfplanes(
        velocity, points[near], velocity[None, :].repeat(len(near), 0), np.full(len(near), robot.radius + cfg.margin),
        cfg.static_time_horizon, cfg.dt, 1.0,
    )
    ped_p, ped_d = orca_halfplanes(
        velocity, peds[:, :2], velocity[None, :] - peds[:, 2:], np.full(len(peds), robot.radius + cfg.ped_radius + cfg.margin),
        cfg.time_horizon, cfg.dt, cfg.responsibility,
    )
    lines_p, lines_d = np.concatenate([static_p, ped_p]), np.concatenate([static_d, ped_d])
    count, result = linear_program2(lines_p, lines_d, robot.v_max, preferred)
    feasible = count == len(lines_p)
    if not feasible:
        result = linear_program3(lines_p, lines_d, len(near), count, robot.v_max, result)
    static_ok = bool(np.all(_det(static_d, static_p - result) <= 1e-6))
    return result, preferred, static_ok, {"feasible": feasible, "num_static": len(near), "num_peds": len(peds)}


@register_planner("orca")
class ORCAPlanner(SteeringPlanner):
    name = "orca"
    config_type = ORCAConfig

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        cfg = self.config
        obs = obs.sanitized()
        velocity, preferred, safe, info = orca_velocity(obs, cfg)
        info["velocity"] = velocity
        v0 = float(obs.velocity[0])
        window = dynamic_window(v0, self._omega, cfg.robot, cfg.dt)
        timings = {"total": (time.perf_counter() - start) * 1e3}
        if not safe:  # the controller brakes; the robot slows its turn too
            self._omega = float(np.clip(0.0, window[2], window[3]))
            return velocity_plan(braking_path(v0, cfg.robot, self.basis.times), None, self.basis, obs, cfg.robot,
                                 feasible=False, info=info)
        command = steer(velocity, window, cfg.steer, cfg.robot)
        path = pursuit_path(lambda *_: velocity, v0, self._omega, cfg.steer, cfg.robot, cfg.dt, self.basis.times)  # (N, 2)
        self._omega = command[1]
        timings["total"] = (time.perf_counter() - start) * 1e3
        return velocity_plan(path, command, self.basis, obs, cfg.robot, timings=timings, info=info)
