"""Turns a Plan (ego-frame trajectory) into a unicycle command (v, omega).

Pure pursuit on the chosen trajectory: the speed is the plan's speed a little ahead, the turn rate steers
towards the point the plan reaches after `lookahead` seconds. A plan that is not safe brakes (v = 0 within the
robot's deceleration limit, which the robot applies); a plan that carries its own command is applied as is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.planning.base import Plan
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis


@dataclass(frozen=True)
class ControllerConfig:
    lookahead: float = 0.6
    """seconds along the plan to the pure-pursuit target point"""
    speed_time: float = 0.3
    """the commanded speed is the plan's mean speed over the first `speed_time` seconds"""
    v_max: float = 1.0
    omega_max: float = 1.5
    turn_gain: float = 2.0
    """rotate-in-place gain (rad/s per rad) when the target is behind or the plan is nearly stationary"""

    def __post_init__(self):
        for name in ("lookahead", "speed_time", "v_max", "omega_max", "turn_gain"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"ControllerConfig.{name} must be positive, got {v!r}")


class Controller:
    def __init__(self, config: ControllerConfig = ControllerConfig(), basis: BernsteinBasis = DEFAULT_BASIS):
        self.config = config
        self.basis = basis
        tau = np.array([config.speed_time, config.lookahead]) / basis.horizon
        self._P = basis.matrices_at(np.clip(tau, 0.0, 1.0))[0]  # (2, n+1): rows at speed_time, lookahead

    def command(self, plan: Plan) -> tuple[float, float]:
        cfg = self.config
        if not plan.safe:  # an unsafe plan always brakes, whatever command it carries
            return 0.0, 0.0
        if plan.command is not None:
            v, w = plan.command
            return float(np.clip(v, 0.0, cfg.v_max)), float(np.clip(w, -cfg.omega_max, cfg.omega_max))
        pts = (self._P @ np.asarray(plan.coeffs, np.float64).T)  # (2, 2): position at speed_time, lookahead
        start = np.asarray(plan.coeffs, np.float64)[:, 0]
        speed = float(np.linalg.norm(pts[0] - start)) / cfg.speed_time
        target = pts[1] - start
        dist = float(np.linalg.norm(target))
        angle = float(np.arctan2(target[1], target[0])) if dist > 1e-6 else 0.0
        if dist < 0.05:
            return 0.0, 0.0
        if abs(angle) > np.pi / 2:  # target behind: turn in place
            return 0.0, float(np.clip(cfg.turn_gain * angle, -cfg.omega_max, cfg.omega_max))
        v = float(np.clip(speed, 0.0, cfg.v_max))
        kappa = 2.0 * target[1] / dist**2
        w = v * kappa if v > 0.1 else cfg.turn_gain * angle
        w = float(np.clip(w, -cfg.omega_max, cfg.omega_max))
        # slow down for sharp turns so the path is followed rather than cut
        v = min(v, cfg.v_max * max(0.2, 1.0 - abs(w) / cfg.omega_max * 0.5))
        return v, w
