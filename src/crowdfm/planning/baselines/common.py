"""Pieces shared by the velocity-space baselines (goal, DWA, SFM, ORCA): unicycle kinematics, the dynamic
window, steering a unicycle towards a desired holonomic velocity, and packing a command into a ``Plan``.

Ego frame throughout: the robot at the origin heading along +x. A command is (v, omega) held for one control
step ``dt``; the robot realises it when it lies in the dynamic window around the current (v, omega).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan
from crowdfm.planning.selection import plan_safety
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import BernsteinBasis


def check_positive(owner: str, **values: float) -> None:
    """Raise ConfigError naming `owner.field` for the first value that is not a positive finite number."""
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ConfigError(f"{owner}.{name} must be a positive finite number, got {value!r}")


def wrap_angle(a):
    """Angles (any shape) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class SteerConfig:
    """How a desired holonomic velocity becomes a unicycle command (used by goal, SFM and ORCA)."""

    turn_time: float = 0.5
    """seconds to remove the heading error: omega = error / turn_time (then clipped to omega_max)"""
    full_speed_angle: float = 0.35
    """heading error (rad) up to which the full desired speed is driven"""
    stop_angle: float = float(np.pi / 2)
    """heading error (rad) from which the robot only turns in place; speed falls linearly in between"""

    def __post_init__(self):
        check_positive("SteerConfig", turn_time=self.turn_time, full_speed_angle=self.full_speed_angle)
        if not (self.full_speed_angle < self.stop_angle <= np.pi):
            raise ConfigError(
                f"SteerConfig.stop_angle must lie in (full_speed_angle={self.full_speed_angle}, pi], got {self.stop_angle!r}"
            )


def turned(vector: np.ndarray, angle: float) -> np.ndarray:
    """The 2D vector (2,) rotated by `angle` rad (counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


def dynamic_window(v0: float, omega0: float, robot: RobotSpec, dt: float) -> tuple[float, float, float, float]:
    """(v_lo, v_hi, omega_lo, omega_hi): the commands reachable within one step dt from (v0, omega0)."""
    v0 = _clip(float(v0), 0.0, robot.v_max)
    omega0 = _clip(float(omega0), -robot.omega_max, robot.omega_max)
    return (
        max(0.0, v0 - robot.a_max * dt),
        min(robot.v_max, v0 + robot.a_max * dt),
        max(-robot.omega_max, omega0 - robot.alpha_max * dt),
        min(robot.omega_max, omega0 + robot.alpha_max * dt),
    )


def steer(desired: np.ndarray, window: tuple[float, float, float, float], cfg: SteerConfig, robot: RobotSpec) -> tuple[float, float]:
    """The unicycle command within `window` that best follows the desired velocity `desired` (2,) (ego frame):
    turn at error / turn_time, drive the desired speed when roughly aligned, only turn when it is far off."""
    dx, dy = float(desired[0]), float(desired[1])
    speed = math.hypot(dx, dy)
    error = math.atan2(dy, dx) if speed > 1e-9 else 0.0
    scale = _clip((cfg.stop_angle - abs(error)) / (cfg.stop_angle - cfg.full_speed_angle), 0.0, 1.0)
    v_lo, v_hi, w_lo, w_hi = window
    return _clip(min(speed, robot.v_max) * scale, v_lo, v_hi), _clip(error / cfg.turn_time, w_lo, w_hi)


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


def _arc_offset(dist, theta):
    """Displacement (x, y) after an arc of length `dist` turning by `theta` from heading +x (any shapes):
    x = R sin(theta), y = R (1 - cos theta) with R = dist / theta, written with sinc so theta = 0 is exact."""
    return dist * np.sinc(theta / np.pi), dist * np.sin(theta / 2) * np.sinc(theta / (2 * np.pi))


def arc_poses(v: np.ndarray, omega: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unicycle arcs from the origin at constant (v, omega), closed form.

    v, omega: (A,); times: (T,) -> positions (A, T, 2), headings (A, T)."""
    times = np.asarray(times, np.float64)[None, :]
    theta = np.asarray(omega, np.float64)[:, None] * times  # (A, T)
    x, y = _arc_offset(np.asarray(v, np.float64)[:, None] * times, theta)
    return np.stack([x, y], axis=-1), theta


def pursuit_path(
    desired_at: Callable[[np.ndarray, np.ndarray, float], np.ndarray], v0: float, omega0: float, cfg: SteerConfig,
    robot: RobotSpec, dt: float, times: np.ndarray,
) -> np.ndarray:
    """The path (T, 2) at `times` of a unicycle starting at the origin with (v0, omega0) that steers, step by
    step within its dynamic window, towards desired_at(position (2,), velocity (2,), t) -> (2,): a desired
    velocity given, like position and velocity, in the initial ego frame. Scalar math: ~5 us a step."""
    steps = int(np.ceil(times[-1] / dt)) + 1
    pose = np.zeros((steps + 1, 3))  # (x, y, theta) at t = k dt
    x = y = th = 0.0
    v, omega = float(v0), float(omega0)
    for k in range(steps):
        c, s = math.cos(th), math.sin(th)
        dx, dy = desired_at(pose[k, :2], np.array([v * c, v * s]), k * dt)
        local = (c * dx + s * dy, -s * dx + c * dy)
        v, omega = steer(local, dynamic_window(v, omega, robot, dt), cfg, robot)
        ax, ay = _arc_step(v * dt, omega * dt)
        x, y, th = x + c * ax - s * ay, y + s * ax + c * ay, th + omega * dt
        pose[k + 1] = x, y, th
    grid = np.arange(steps + 1) * dt
    return np.stack([np.interp(times, grid, pose[:, 0]), np.interp(times, grid, pose[:, 1])], axis=-1)


def _arc_step(dist: float, theta: float) -> tuple[float, float]:
    """Scalar `_arc_offset`: (R sin theta, 2 R sin^2(theta / 2)) with R = dist / theta."""
    if abs(theta) < 1e-9:
        return dist, 0.0
    radius = dist / theta
    return radius * math.sin(theta), 2.0 * radius * math.sin(theta / 2) ** 2


def braking_path(v0: float, robot: RobotSpec, times: np.ndarray) -> np.ndarray:
    """(T, 2) straight-ahead path of the robot braking from v0 at a_max."""
    t = np.minimum(times, max(v0, 0.0) / robot.a_max)
    x = max(v0, 0.0) * t - 0.5 * robot.a_max * t**2
    return np.stack([x, np.zeros_like(x)], axis=-1)


def velocity_plan(
    path: np.ndarray, command: tuple[float, float] | None, basis: BernsteinBasis, obs: Observation,
    robot: RobotSpec, feasible: bool = True, **extra
) -> Plan:
    """A Plan whose trajectory is `path` (N, 2) at `basis.times` (fit to coefficients) and whose command is
    (v, omega), or None (a braking path: the controller tracks it). `safe` is the one definition of
    `crowdfm.planning.selection.plan_safety` on that trajectory; `feasible` (the planner's own verdict, False when
    it found no admissible motion) goes to info. `extra` goes to Plan (timings, info, ...)."""
    coeffs = basis.fit(path)  # (2, n+1)
    safe, clearance = plan_safety(coeffs, obs, robot=robot, basis=basis)
    info = {**extra.pop("info", {}), "feasible": feasible, "clearance_safe_horizon": clearance}
    return Plan(coeffs=coeffs, waypoints=basis.positions(coeffs), safe=safe, command=command, info=info, **extra)


class SteeringPlanner:
    """What the velocity-choosing baselines share: a config (`config_type()` by default), the basis their
    rollouts are fitted to, and the last commanded turn rate (the observation carries only the linear velocity)."""

    config_type: type

    def __init__(self, config=None, basis=None):
        from crowdfm.trajectory import DEFAULT_BASIS

        self.config = config or self.config_type()
        self.basis = basis or DEFAULT_BASIS
        self.reset()

    def reset(self) -> None:
        self._omega = 0.0
