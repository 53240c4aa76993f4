"""The raw sensor frame, for planners that read the sensors themselves rather than the `Observation` made of them.

Every planner gets an `Observation` (the 100 nearest voxel-downsampled LiDAR points, the 10 nearest tracks, a
subgoal 3 m ahead). DRL-VO's network reads the full LiDAR scan (its history at 20 Hz), every pedestrian in a
20 m x 20 m window and a pure-pursuit point on the global path, none of which survive that reduction. A planner
that wants them has a `sense(RawSensors)` method; the closed-loop runner calls it with `World.raw_sensors()`
before each `plan` (`crowdfm.planning.base`). Ego frame throughout (robot at the origin, x forward, y left).

`RawSensors.from_observation` makes an approximate frame out of an `Observation` for callers that have only
that (the fuzz tests, a robot driver that builds Observations): a pseudo-scan of the observation's points, its
tracks, and a straight path to its subgoal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation


@dataclass(frozen=True)
class RawSensors:
    ranges: np.ndarray
    """(B,) LiDAR ranges, m, beam i at angle_min + i * angle_increment; `range_max` where nothing was hit"""
    angle_min: float
    """ego-frame angle of beam 0, rad"""
    angle_increment: float
    """angle between neighbouring beams, rad (> 0)"""
    range_max: float
    """the scanner's maximum range, m: a beam reading it (or more, NaN or inf) saw nothing"""
    people: np.ndarray
    """(P, 4) every tracked person (x, y, vx, vy): position and world velocity rotated into the ego frame"""
    path: np.ndarray
    """(L >= 1, 2) the global path from near the robot to the goal, ego frame"""

    def __post_init__(self):
        ranges = np.asarray(self.ranges, np.float64)
        if ranges.ndim != 1 or len(ranges) < 2:
            raise CrowdFMError(f"RawSensors.ranges must have shape (B >= 2,), got {ranges.shape}")
        for name in ("angle_min", "angle_increment", "range_max"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise CrowdFMError(f"RawSensors.{name} must be finite, got {value!r}")
        if not (self.angle_increment > 0 and self.range_max > 0):
            raise CrowdFMError(f"RawSensors.angle_increment and range_max must be positive, got "
                               f"{self.angle_increment!r}, {self.range_max!r}")
        people = np.asarray(self.people, np.float64).reshape(-1, 4) if np.size(self.people) else np.zeros((0, 4))
        if not np.all(np.isfinite(people)):
            raise CrowdFMError("RawSensors.people must be finite (drop the tracks that are not)")
        path = np.asarray(self.path, np.float64)
        if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0 or not np.all(np.isfinite(path)):
            raise CrowdFMError(f"RawSensors.path must be a finite (L >= 1, 2) array, got shape {path.shape}")
        object.__setattr__(self, "ranges", ranges)
        object.__setattr__(self, "people", people)
        object.__setattr__(self, "path", path)

    @classmethod
    def from_observation(cls, obs: Observation, beams: int = 1080, range_max: float = 10.0) -> RawSensors:
        """An approximate frame from an `Observation`: a full-circle scan of `beams` beams in which each beam
        reads the nearest of the observation's points inside its angular cell (range_max elsewhere), the
        observation's tracks as the people, and the straight path from the robot to its subgoal."""
        obs = obs.sanitized()
        step = 2 * np.pi / beams
        ranges = np.full(beams, float(range_max))
        pts = obs.points[obs.points_mask].astype(np.float64)  # (n, 2)
        if len(pts):
            dist = np.hypot(pts[:, 0], pts[:, 1])
            beam = np.round((np.arctan2(pts[:, 1], pts[:, 0]) + np.pi) / step).astype(np.int64) % beams
            np.minimum.at(ranges, beam, np.minimum(dist, range_max))
        path = np.stack([np.zeros(2), obs.subgoal.astype(np.float64)])  # (2, 2)
        return cls(ranges=ranges, angle_min=-np.pi, angle_increment=step, range_max=float(range_max),
                   people=obs.peds[obs.peds_mask].astype(np.float64), path=path)
