"""Turns a Plan (ego-frame trajectory) into a unicycle command (v, omega).

Pure pursuit on the chosen trajectory: the speed is the plan's speed a little ahead, the turn rate steers
towards the point the plan reaches after `lookahead` seconds. A plan that is not safe brakes (v = 0 within the
robot's deceleration limit, which the robot applies); a plan that carries its own command is applied, clipped to
the limits.

The controller is the last line of defence before the robot: whatever it is given (NaN or inf coefficients or
command, wrong shapes or dtypes, a malformed command tuple, a `safe` flag that is not a bool, no Plan at all) it
returns finite commands within the robot's limits (`RobotSpec`: [-v_reverse, v_max] x [-omega_max, omega_max]),
and brakes (0, 0) on garbage.
`Controller.last_reason` says why the last command is what it is (one of `REASONS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.planning.base import Plan
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis


@dataclass(frozen=True)
class ControllerConfig:
    lookahead: float = 0.6
    """seconds along the plan to the pure-pursuit target point"""
    speed_time: float = 0.3
    """the commanded speed is the plan's mean speed over the first `speed_time` seconds"""
    turn_gain: float = 2.0
    """rotate-in-place gain (rad/s per rad) when the target is behind or the plan is nearly stationary"""

    def __post_init__(self):
        for name in ("lookahead", "speed_time", "turn_gain"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"ControllerConfig.{name} must be positive, got {v!r}")


REASONS = {
    "track": "pure pursuit of the plan's trajectory",
    "turn": "the pursuit target is behind: turn in place",
    "arrived": "the plan barely moves (target within 5 cm): stop",
    "command": "the plan's own command, clipped to the limits",
    "unsafe": "the plan is flagged unsafe (and not evasive): brake",
    "evade": "the plan is unsafe but a deliberate evasive choice (`Plan.evasive`): pure pursuit of it",
    "bad plan": "not a Plan (no `safe`, `command` or `coeffs`): brake",
    "bad safe": "the plan's `safe` flag is not a bool: brake",
    "bad command": "the plan's command is not two finite real numbers: brake",
    "bad coeffs": "the plan's coefficients are not a finite real (2, n+1) array: brake",
    "non-finite": "the pursuit target or command came out non-finite (overflow): brake",
}
"""every value `Controller.last_reason` takes, and what it means"""


def _finite_real_array(value, shape: tuple[int, ...]) -> np.ndarray | None:
    """`value` as a float64 array of `shape` when it is one of finite real numbers (bool, int or float), else None."""
    try:
        arr = np.asarray(value)
    except Exception:  # a ragged sequence or an object numpy cannot take in
        return None
    if arr.dtype.kind not in "biuf" or arr.shape != shape:  # strings, objects, complex numbers, wrong shapes
        return None
    with np.errstate(over="ignore"):
        arr = arr.astype(np.float64)
    return arr if np.all(np.isfinite(arr)) else None


class Controller:
    def __init__(self, config: ControllerConfig = ControllerConfig(), basis: BernsteinBasis = DEFAULT_BASIS,
                 robot: RobotSpec = RobotSpec()):
        self.config = config
        self.basis = basis
        self.robot = robot
        tau = np.array([config.speed_time, config.lookahead]) / basis.horizon
        self._P = basis.matrices_at(np.clip(tau, 0.0, 1.0))[0]  # (2, n+1): rows at speed_time, lookahead

        self.last_reason: str | None = None
        """why the last `command` returned what it did: a key of `REASONS` (None before the first call)"""

    def command(self, plan: Plan) -> tuple[float, float]:
        """(v, omega), always finite and within the limits; (0, 0) when the plan is unsafe or malformed."""
        with np.errstate(all="ignore"):  # overflow in a huge plan is caught below, not warned about
            reason, v, w = self._command(plan)
        if not (np.isfinite(v) and np.isfinite(w)):
            reason, v, w = "non-finite", 0.0, 0.0
        self.last_reason = reason
        robot = self.robot
        return float(min(max(v, robot.v_min), robot.v_max)), float(min(max(w, -robot.omega_max), robot.omega_max))

    def _command(self, plan) -> tuple[str, float, float]:
        cfg, robot = self.config, self.robot
        if not all(hasattr(plan, name) for name in ("safe", "command", "coeffs")):
            return "bad plan", 0.0, 0.0
        if not isinstance(plan.safe, (bool, np.bool_)):
            return "bad safe", 0.0, 0.0
        evading = not plan.safe and getattr(plan, "evasive", False) is True  # a deliberate escape: follow it
        if not plan.safe and not evading:  # an unsafe plan brakes, whatever command it carries
            return "unsafe", 0.0, 0.0
        if plan.command is not None:
            command = _finite_real_array(plan.command, (2,))
            if command is None:
                return "bad command", 0.0, 0.0
            return "command", float(command[0]), float(command[1])
        coeffs = _finite_real_array(plan.coeffs, (2, self.basis.num_coeffs))
        if coeffs is None:
            return "bad coeffs", 0.0, 0.0
        pts = self._P @ coeffs.T  # (2, 2): position at speed_time, lookahead
        start = coeffs[:, 0]
        speed = float(np.linalg.norm(pts[0] - start)) / cfg.speed_time
        target = pts[1] - start
        dist = float(np.linalg.norm(target))
        if not (np.isfinite(speed) and np.isfinite(dist)):
            return "non-finite", 0.0, 0.0
        angle = float(np.arctan2(target[1], target[0])) if dist > 1e-6 else 0.0
        if dist < 0.05:
            return "arrived", 0.0, 0.0
        if abs(angle) > np.pi / 2:  # target behind: turn in place
            return "turn", 0.0, cfg.turn_gain * angle
        v = min(speed, robot.v_max)
        kappa = 2.0 * float(target[1]) / dist**2
        w = v * kappa if v > 0.1 else cfg.turn_gain * angle
        w = min(max(w, -robot.omega_max), robot.omega_max)
        # slow down for sharp turns so the path is followed rather than cut
        v = min(v, robot.v_max * max(0.2, 1.0 - abs(w) / robot.omega_max * 0.5))
        return ("evade" if evading else "track"), v, w
