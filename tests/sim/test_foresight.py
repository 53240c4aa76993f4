"""Foresight for the expert: the fitted constant velocities against a plain least-squares fit of a separate
rollout, and the live world left untouched."""

import copy

import numpy as np
import pytest

from crowdfm.errors import ConfigError
from crowdfm.sim.foresight import STEP_DT, foresight_observation, future_velocities
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.world import World


@pytest.fixture(scope="module")
def warm_world():
    world = World(load_scenario("social_contexts", agents=20))
    world.reset(5)
    for _ in range(10):
        world.step(0.5, 0.1)
    return world


def _rollout_positions(world, horizon, sample_dt):
    """Reference: step a copy of the crowd by hand, robot held at constant velocity; positions at the sample times."""
    crowd = copy.deepcopy(world.crowd)
    dt = max(world.config.dt, min(STEP_DT, sample_dt))
    p, v = world.robot.position.copy(), world.robot.velocity_world.copy()
    times, positions, valid = [], [], crowd.valid.copy()
    for k in range(1, int(round(horizon / dt)) + 1):
        crowd.step(dt, robot_position=p + v * (k - 1) * dt, robot_velocity=v, robot_radius=world.config.robot.radius)
        if k % int(round(sample_dt / dt)) == 0:
            times.append(k * dt)
            positions.append(crowd.positions.copy())
            valid &= crowd.valid
    return np.array(times), np.array(positions), valid  # (T,), (T, P, 2), (P,)


@pytest.mark.parametrize("horizon", [1.0, 3.0])
def test_fitted_velocity_is_the_least_squares_constant_velocity(warm_world, horizon):
    times, positions, valid = _rollout_positions(warm_world, horizon, 0.25)
    p0 = warm_world.crowd.positions
    fitted = future_velocities(warm_world, horizon, 0.25)
    for i in np.flatnonzero(valid):
        # min_v sum_k |p_k - p0 - v t_k|^2, solved by numpy's least squares per axis
        ref = np.linalg.lstsq(times[:, None], positions[:, i] - p0[i], rcond=None)[0][0]
        np.testing.assert_allclose(fitted[i], ref, atol=1e-9)
    residual = positions[:, valid] - p0[valid] - times[:, None, None] * fitted[valid]
    for scale in (0.9, 1.1):  # a local minimum of the squared error in every direction
        worse = positions[:, valid] - p0[valid] - times[:, None, None] * scale * fitted[valid]
        assert np.sum(worse**2) >= np.sum(residual**2) - 1e-12


def test_the_live_world_is_untouched(warm_world):
    twin = copy.deepcopy(warm_world)
    future_velocities(warm_world, 2.0)
    foresight_observation(warm_world, warm_world.observe(), 2.0)
    np.testing.assert_array_equal(warm_world.crowd.positions, twin.crowd.positions)
    a, _ = warm_world.step(0.4, 0.0)
    b, _ = twin.step(0.4, 0.0)
    np.testing.assert_array_equal(a.peds, b.peds)
    np.testing.assert_array_equal(warm_world.crowd.positions, twin.crowd.positions)


def test_short_foresight_is_the_present_velocity(warm_world):
    """Over one step the fitted velocity is the present one up to one step of acceleration."""
    fitted = future_velocities(warm_world, STEP_DT, STEP_DT)
    valid = warm_world.crowd.valid
    assert np.abs(fitted[valid] - warm_world.crowd.velocities[valid]).max() < 10.0 * STEP_DT


def test_foresight_observation_keeps_everything_but_the_tracks(warm_world):
    obs = warm_world.observe()
    seen = foresight_observation(warm_world, obs, 2.0)
    for name in ("points", "points_mask", "heading", "subgoal", "goal", "velocity", "acceleration"):
        np.testing.assert_array_equal(getattr(seen, name), getattr(obs, name), err_msg=name)
    assert seen.peds_mask.any()
    np.testing.assert_allclose(seen.peds[seen.peds_mask, :2], obs.peds[obs.peds_mask, :2], atol=1e-9)
    # the tracks move at the fitted velocities, rotated into the ego frame
    theta = warm_world.robot.pose[2]
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    fitted_ego = future_velocities(warm_world, 2.0) @ rot
    for row in seen.peds[seen.peds_mask]:
        assert np.min(np.linalg.norm(fitted_ego - row[2:], axis=1)) < 1e-5  # tracks are float32


@pytest.mark.parametrize("kw", [{"horizon": 0.0}, {"horizon": float("nan")}, {"horizon": True}, {"horizon": 1.0, "sample_dt": -1.0}])
def test_bad_horizon_names_it(warm_world, kw):
    with pytest.raises(ConfigError, match=next(iter(k for k in kw if k != "horizon" or len(kw) == 1))):
        future_velocities(warm_world, **kw)
