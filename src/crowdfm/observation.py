"""What a planner sees in one cycle, in the ego frame (robot at the origin, x forward, y left).

Everything is numpy float32 with explicit masks for padded sets (docs/ARCHITECTURE.md "Conventions"). The gymnasium environment
returns ``Observation.as_dict()``; planners take an ``Observation``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields

import numpy as np

from crowdfm.errors import CrowdFMError

NUM_POINTS = 100
"""default number N_pts of point-cloud points kept (the nearest after voxel downsampling)"""
NUM_PEDS = 10
"""default number of tracked pedestrians (the nearest)"""


MIRROR_SIGNS = {
    "points": np.array([1, -1], np.float32), "peds": np.array([1, -1, 1, -1], np.float32),
    **{name: np.array([1, -1], np.float32) for name in ("heading", "subgoal", "goal", "velocity", "acceleration")},
}
"""per field, the factor over its last axis that reflects it across the ego x axis (masks are unchanged)"""


def _short(value) -> str:
    """A short one-line rendering of a bad field value for an error message."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 80 else text[:77] + "..."


def _as_field(name: str, value) -> np.ndarray:
    """`value` as the field's array: float32 for the numeric fields, bool for the masks. Anything that is not an
    array of real numbers (strings, objects, complex numbers, ragged lists), or a mask with values other than 0 and 1,
    raises CrowdFMError naming the field and the value. Floats beyond float32's range become +-inf (and are then
    treated as any non-finite value: masked in the point and track sets, an error in the robot's state)."""
    try:
        arr = np.asarray(value)
    except Exception:  # ragged nested sequences, objects numpy cannot take in
        raise CrowdFMError(f"observation field {name} must be an array of numbers, got {_short(value)}") from None
    if arr.dtype.kind not in "biuf":
        raise CrowdFMError(f"observation field {name} must hold real numbers, got dtype {arr.dtype}: {_short(value)}")
    if name.endswith("_mask"):
        if arr.dtype.kind != "b" and not np.all((arr == 0) | (arr == 1)):
            raise CrowdFMError(f"observation field {name} must hold booleans (or 0/1), got {_short(value)}")
        return arr.astype(bool)
    with np.errstate(over="ignore"):
        return arr.astype(np.float32)


@dataclass
class Observation:
    points: np.ndarray
    """(N_pts, 2) LiDAR points, ego frame, nearest first; padded rows are zero"""
    points_mask: np.ndarray
    """(N_pts,) bool, True where `points` is a real point"""
    peds: np.ndarray
    """(M, 4) tracked pedestrians (x, y, vx, vy), ego frame (velocity: world velocity rotated into ego axes)"""
    peds_mask: np.ndarray
    """(M,) bool, True where `peds` is a real track"""
    heading: np.ndarray
    """(2,) unit vector towards the subgoal, ego frame"""
    subgoal: np.ndarray
    """(2,) subgoal position (on the global path ~3 m ahead), ego frame"""
    goal: np.ndarray
    """(2,) final goal position, ego frame"""
    velocity: np.ndarray
    """(2,) robot velocity, ego frame (a unicycle has (v, 0))"""
    acceleration: np.ndarray
    """(2,) robot acceleration, ego frame"""

    def __post_init__(self):
        for f in fields(self):
            setattr(self, f.name, _as_field(f.name, getattr(self, f.name)))
        if self.points.ndim != 2 or self.points.shape[1] != 2:
            raise CrowdFMError(f"points must have shape (N, 2), got {self.points.shape}")
        if self.points_mask.shape != self.points.shape[:1]:
            raise CrowdFMError(f"points_mask must have shape {self.points.shape[:1]}, got {self.points_mask.shape}")
        if self.peds.ndim != 2 or self.peds.shape[1] != 4:
            raise CrowdFMError(f"peds must have shape (M, 4), got {self.peds.shape}")
        if self.peds_mask.shape != self.peds.shape[:1]:
            raise CrowdFMError(f"peds_mask must have shape {self.peds.shape[:1]}, got {self.peds_mask.shape}")
        for name in ("heading", "subgoal", "goal", "velocity", "acceleration"):
            if getattr(self, name).shape != (2,):
                raise CrowdFMError(f"{name} must have shape (2,), got {getattr(self, name).shape}")

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "Observation":
        return cls(**{f.name: d[f.name] for f in fields(cls)})

    def validate_finite(self) -> None:
        """Raise CrowdFMError naming the first field with NaN/inf among the *real* (unmasked) entries."""
        checks = {
            "points": self.points[self.points_mask],
            "peds": self.peds[self.peds_mask],
            "heading": self.heading,
            "subgoal": self.subgoal,
            "goal": self.goal,
            "velocity": self.velocity,
            "acceleration": self.acceleration,
        }
        for name, value in checks.items():
            if not np.all(np.isfinite(value)):
                raise CrowdFMError(f"observation field {name} holds non-finite values: {value.ravel()[:6].tolist()}")

    def sanitized(self) -> "Observation":
        """A copy where non-finite points and pedestrian tracks are masked out (documented behaviour of
        every planner: a NaN LiDAR return or track is dropped, never propagated). The robot's own state
        (heading, goal, velocity, acceleration) must be finite: that raises. An observation that is clean already
        (every real row finite, padded rows zero: what the simulator and `sanitized` itself give) comes back as a
        shallow copy sharing its arrays, without re-validating the fields: a planning cycle calls this several
        times (about 0.5 ms each for the full copy on one core)."""
        pm = self.points_mask & np.all(np.isfinite(self.points), axis=1)
        dm = self.peds_mask & np.all(np.isfinite(self.peds), axis=1)
        if (np.array_equal(pm, self.points_mask) and np.array_equal(dm, self.peds_mask)
                and not self.points[~pm].any() and not self.peds[~dm].any()):
            self.validate_finite()
            return copy.copy(self)
        out = Observation(
            points=np.where(pm[:, None], self.points, 0.0),
            points_mask=pm,
            peds=np.where(dm[:, None], self.peds, 0.0),
            peds_mask=dm,
            heading=self.heading,
            subgoal=self.subgoal,
            goal=self.goal,
            velocity=self.velocity,
            acceleration=self.acceleration,
        )
        out.validate_finite()
        return out

    def scaled(self, factor: float) -> "Observation":
        """The same scene in a world whose lengths are multiplied by `factor` (> 0), over the same times: every
        position, velocity and acceleration times `factor`, the heading (a unit vector) unchanged. Someone
        walking at speed u sees in the scaled world a scene in which they walk at factor * u."""
        if not (np.isfinite(factor) and factor > 0):
            raise CrowdFMError(f"scale factor must be a positive finite number, got {factor!r}")
        return Observation(
            points=self.points * factor, points_mask=self.points_mask, peds=self.peds * factor,
            peds_mask=self.peds_mask, heading=self.heading, subgoal=self.subgoal * factor, goal=self.goal * factor,
            velocity=self.velocity * factor, acceleration=self.acceleration * factor,
        )

    def mirrored(self) -> "Observation":
        """The same scene reflected across the ego x axis (y -> -y: left and right swapped): every field times
        its `MIRROR_SIGNS` (a pedestrian's y and vy change sign; a unicycle's (v, 0) velocity is unchanged)."""
        return Observation(**{f.name: getattr(self, f.name) * MIRROR_SIGNS[f.name] if f.name in MIRROR_SIGNS
                              else getattr(self, f.name) for f in fields(self)})

    @classmethod
    def empty(cls, num_points: int = NUM_POINTS, num_peds: int = NUM_PEDS, goal=(5.0, 0.0), velocity=(0.0, 0.0)) -> "Observation":
        """An observation with no obstacles, goal straight ahead: handy for tests and examples."""
        goal = np.asarray(goal, np.float32)
        n = float(np.linalg.norm(goal)) or 1.0
        return cls(
            points=np.zeros((num_points, 2)),
            points_mask=np.zeros(num_points, bool),
            peds=np.zeros((num_peds, 4)),
            peds_mask=np.zeros(num_peds, bool),
            heading=goal / n,
            subgoal=goal * min(1.0, 3.0 / n),
            goal=goal,
            velocity=np.asarray(velocity, np.float32),
            acceleration=np.zeros(2),
        )
