"""The world and the gymnasium environment, end to end on the package's own small world."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from crowdfm.errors import CrowdFMError
from crowdfm.sim import env as env_module
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.world import OUTCOMES, World, WorldConfig, point_segment_distance


def test_point_segment_distance_against_loop():
    rng = np.random.default_rng(0)
    walls = rng.uniform(-5, 5, (20, 4))
    p = rng.uniform(-5, 5, 2)
    ref = []
    for x1, y1, x2, y2 in walls:
        ts = np.linspace(0, 1, 20001)
        pts = np.stack([x1 + ts * (x2 - x1), y1 + ts * (y2 - y1)], 1)
        ref.append(np.linalg.norm(pts - p, axis=1).min())
    np.testing.assert_allclose(point_segment_distance(p, walls), ref, atol=1e-3)


def test_reset_is_deterministic_and_observation_is_ego_frame():
    world = World(load_scenario("corridor"))
    a = world.reset(seed=3)
    pa = world.crowd.positions.copy()
    b = world.reset(seed=3)
    np.testing.assert_array_equal(pa, world.crowd.positions)
    for k, v in a.as_dict().items():
        np.testing.assert_array_equal(v, b.as_dict()[k], err_msg=k)
    assert np.isclose(np.linalg.norm(a.heading), 1.0)
    # goal in ego frame matches the world geometry
    assert np.isclose(np.linalg.norm(a.goal), np.linalg.norm(world.scenario.goal - world.robot.position), atol=1e-5)
    world.reset(seed=4)
    assert not np.array_equal(pa, world.crowd.positions)


def test_every_substep_recorded_and_timeout():
    cfg = WorldConfig(time_limit=1.0)
    world = World(load_scenario("corridor", agents=0), cfg)
    world.reset(seed=0)
    outcome = None
    steps = 0
    while outcome is None:
        _, outcome = world.step(0.0, 0.0)
        steps += 1
    assert outcome == "timeout" and steps == 10
    assert len(world.frames) == 1 + 10 * cfg.substeps
    np.testing.assert_allclose(np.diff([f["t"] for f in world.frames]), cfg.dt)
    with pytest.raises(CrowdFMError, match="after the episode ended"):
        world.step(0.0, 0.0)


def test_driving_into_a_wall_is_a_wall_collision():
    sc = load_scenario("corridor", agents=0)
    world = World(sc, WorldConfig(time_limit=60.0))
    world.reset(seed=0)
    world.robot.pose[2] = np.pi / 2  # face the side wall
    outcome = None
    while outcome is None:
        _, outcome = world.step(1.0, 0.0)
    assert outcome == "collision_wall"
    assert point_segment_distance(world.robot.position, sc.walls).min() < world.config.robot.radius


def test_nonfinite_action_rejected():
    world = World(load_scenario("corridor"))
    world.reset(seed=0)
    with pytest.raises(CrowdFMError, match="action must be finite"):
        world.step(float("nan"), 0.0)


def test_gymnasium_env_passes_check_env_and_runs():
    env = gym.make(env_module.ENV_ID, scenario="corridor")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    for _ in range(20):
        obs, r, term, trunc, info = env.step(np.array([0.5, 0.0], np.float32))
        assert np.isfinite(r)
        assert info["outcome"] in (None, *OUTCOMES)
        if term or trunc:
            break
    with pytest.raises(CrowdFMError):
        env.step(np.array([np.inf, 0.0]))
