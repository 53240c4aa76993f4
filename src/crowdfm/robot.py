"""The one description of the robot: body radius and motion limits, read by the simulator, the projection,
the cost function, the controller and every baseline.

Defaults: a differential-drive robot of radius 0.3 m at up to 1 m/s and 1 m/s^2 (CrowdSurfer's PRIEST
configuration), 1.5 rad/s and 3 rad/s^2 of turn. `v_reverse` is the largest backward
speed (0: the robot cannot reverse; a Pioneer 3-DX can).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import ConfigError


@dataclass(frozen=True)
class RobotSpec:
    radius: float = 0.3
    """body radius in m (contact with a wall closer than this; with a pedestrian closer than this plus theirs)"""
    v_max: float = 1.0
    """maximum forward speed, m/s"""
    v_reverse: float = 0.0
    """maximum backward speed, m/s (0: no reversing)"""
    omega_max: float = 1.5
    """maximum turn rate, rad/s"""
    a_max: float = 1.0
    """maximum linear acceleration / deceleration, m/s^2"""
    alpha_max: float = 3.0
    """maximum angular acceleration, rad/s^2"""

    def __post_init__(self):
        for name in ("radius", "v_max", "omega_max", "a_max", "alpha_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"RobotSpec.{name} must be a positive finite number, got {v!r}")
        v = self.v_reverse
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise ConfigError(f"RobotSpec.v_reverse must be a finite number >= 0, got {v!r}")

    @property
    def v_min(self) -> float:
        """The lowest signed speed the robot can drive, m/s (-v_reverse; exactly 0.0 without reversing)."""
        return -float(self.v_reverse) if self.v_reverse else 0.0
