"""Differential-drive (unicycle) robot with velocity and acceleration limits."""

from __future__ import annotations

import numpy as np

from crowdfm.errors import CrowdFMError
from crowdfm.robot import RobotSpec


class Robot:
    """State (x, y, theta, v, omega) in the world frame; `step` applies a command within the limits."""

    def __init__(self, config: RobotSpec = RobotSpec(), pose=(0.0, 0.0, 0.0)):
        self.config = config
        self.reset(pose)

    def reset(self, pose=(0.0, 0.0, 0.0)) -> None:
        self.pose = np.asarray(pose, dtype=np.float64).copy()  # (3,) x, y, theta
        self.v = 0.0
        self.omega = 0.0
        self.accel = 0.0

    @property
    def position(self) -> np.ndarray:
        return self.pose[:2]

    @property
    def velocity_world(self) -> np.ndarray:
        """(2,) world-frame velocity."""
        c, s = np.cos(self.pose[2]), np.sin(self.pose[2])
        return np.array([self.v * c, self.v * s])

    def clip_command(self, v_cmd: float, omega_cmd: float, dt: float) -> tuple[float, float]:
        """The command the robot can realise within its speed and acceleration limits over dt."""
        cfg = self.config
        v = float(np.clip(v_cmd, cfg.v_min, cfg.v_max))
        w = float(np.clip(omega_cmd, -cfg.omega_max, cfg.omega_max))
        v = float(np.clip(v, self.v - cfg.a_max * dt, self.v + cfg.a_max * dt))
        w = float(np.clip(w, self.omega - cfg.alpha_max * dt, self.omega + cfg.alpha_max * dt))
        return max(v, cfg.v_min), w

    def step(self, v_cmd: float, omega_cmd: float, dt: float) -> None:
        """Apply (v_cmd, omega_cmd) for dt seconds (exact unicycle integration)."""
        if not (np.isfinite(v_cmd) and np.isfinite(omega_cmd)):
            raise CrowdFMError(f"action must be finite, got v={v_cmd!r}, omega={omega_cmd!r}")
        v, w = self.clip_command(v_cmd, omega_cmd, dt)
        self.accel = (v - self.v) / dt
        x, y, th = self.pose
        # The arc's chord: length v dt sinc(w dt / 2) along the mean heading th + w dt / 2. (The textbook
        # v / w (sin(th + w dt) - sin th) loses every digit to cancellation when w is tiny but nonzero.)
        chord = v * dt * np.sinc(w * dt / (2 * np.pi))
        x += chord * np.cos(th + w * dt / 2)
        y += chord * np.sin(th + w * dt / 2)
        th = (th + w * dt + np.pi) % (2 * np.pi) - np.pi
        self.pose = np.array([x, y, th])
        self.v, self.omega = v, w
