"""Privileged foresight for the data-generating expert: the crowd's actual next seconds, as constant velocities.

The learned planner only ever sees the present (the tracker's positions and velocities); the expert that labels
its training data can be given more. `future_velocities` rolls a copy of the crowd forward (the live crowd, its
random state included, is untouched) with the robot held at its current velocity, and fits each pedestrian the
constant velocity through its present position that best matches where it actually goes:

    v* = sum_k t_k (p(t_k) - p(0)) / sum_k t_k^2      (least squares over the sample times t_k <= horizon)

`foresight_observation` gives the expert an observation whose tracks are the true nearest pedestrians (no
tracker noise or dropout) moving at v*. Every planner predicts pedestrians at constant velocity, so the expert
needs no other change: it plans against the fitted future. The student is still trained on what it sees (the
observation of the episode), not on this one.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.sim.perception import track_pedestrians


STEP_DT = 0.05
"""s: the rollout's crowd step (the world steps at 0.025 s; twice that halves the cost of the prediction, and the
social force is smooth at this step)"""


def _check_horizon(horizon: float, sample_dt: float) -> None:
    for name, v in (("horizon", horizon), ("sample_dt", sample_dt)):
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"foresight {name} must be a positive number of seconds, got {v!r}")


def future_velocities(world, horizon: float, sample_dt: float = 0.25) -> np.ndarray:
    """(P, 2) world-frame constant velocities that best fit each pedestrian's simulated next `horizon` seconds
    (see the module docstring); a pedestrian that is not valid now or leaves the scene keeps its present velocity.
    The robot is held at its present position and velocity in the rollout (its own future is what is planned)."""
    _check_horizon(horizon, sample_dt)
    crowd = copy.deepcopy(world.crowd)
    dt = max(world.config.dt, min(STEP_DT, sample_dt))
    p0 = crowd.positions.copy()  # (P, 2)
    present = crowd.velocities.copy()
    valid = crowd.valid.copy()
    robot_p = world.robot.position.copy()
    robot_v = np.asarray(world.robot.velocity_world, float).copy()
    num = np.zeros_like(p0)  # (P, 2) sum t (p(t) - p0)
    den = 0.0  # sum t^2
    steps = max(1, int(round(horizon / dt)))
    every = max(1, int(round(sample_dt / dt)))
    t = 0.0
    for k in range(1, steps + 1):
        crowd.step(dt, robot_position=robot_p + robot_v * t, robot_velocity=robot_v, robot_radius=world.config.robot.radius)
        t = k * dt
        if k % every == 0 or k == steps:
            valid &= crowd.valid
            num += t * np.where(valid[:, None], crowd.positions - p0, 0.0)
            den += t * t
    fitted = num / den
    return np.where(valid[:, None], fitted, present)


def foresight_observation(world, obs: Observation, horizon: float, sample_dt: float = 0.25) -> Observation:
    """`obs` with its tracks replaced by the true nearest pedestrians (the world's tracker range, field of view and
    slot count, without noise or dropout) moving at `future_velocities` (ego frame, like every track)."""
    velocities = future_velocities(world, horizon, sample_dt)
    crowd = world.crowd
    tracker = dataclasses.replace(world.config.tracker, position_noise=0.0, velocity_noise=0.0, dropout=0.0)
    peds, mask = track_pedestrians(world.robot.pose, crowd.positions, velocities, crowd.valid, tracker)
    return dataclasses.replace(obs, peds=peds.astype(np.asarray(obs.peds).dtype), peds_mask=mask)
