"""DrlVoEnv: reset/step, its reward is the sum of its terms, episodes end as DRL-VO's do, seeds repeat."""

from __future__ import annotations

import numpy as np
import pytest

from crowdfm.errors import CrowdFMError
from crowdfm.planning.drl_vo_inputs import OBS_SIZE
from crowdfm.train.drl_vo_env import DrlVoEnv


@pytest.fixture(scope="module")
def env():
    return DrlVoEnv(scenario="plaza", agents=6)


def test_reset_gives_the_observation_and_a_start_and_goal_4_to_7_m_apart(env):
    x, info = env.reset(seed=3)
    assert x.shape == (OBS_SIZE,) and x.dtype == np.float32 and env.observation_space.contains(x)
    assert 4.2 - 0.15 <= np.hypot(*np.subtract(info["goal"], info["start"])) <= 7.0 + 0.15
    assert env.world.config.control_dt == pytest.approx(0.05) and env.world.config.goal_radius == pytest.approx(0.3)
    np.testing.assert_allclose(env.world.robot.position, info["start"])


def test_step_reward_is_the_sum_of_its_terms_and_the_world_moves_at_20_hz(env):
    env.reset(seed=4)
    t0 = env.world.time
    _, r, _, truncated, info = env.step(np.array([1.0, 0.0]))
    assert env.world.time - t0 == pytest.approx(0.05)
    assert set(info["reward_terms"]) == {"goal", "collision", "rotation", "vo"}
    assert r == pytest.approx(sum(info["reward_terms"].values()))
    assert not truncated and info["steps"] == 1


def test_the_action_maps_to_drl_vo_s_command_through_the_controller():
    env = DrlVoEnv(scenario="plaza", agents=0)
    env.reset(seed=5)
    speeds = []
    for _ in range(15):  # full speed ahead: v -> 0.5 m/s within the acceleration limit (1 m/s^2)
        *_, terminated, _, _ = env.step(np.array([1.0, 0.0]))
        speeds.append((env.world.robot.v, env.controller.last_reason))
        if terminated:
            break
    assert all(v <= 0.5 + 1e-12 for v, _ in speeds)
    assert speeds[9] == (pytest.approx(0.5), "command")  # 0.5 m/s reached after 0.5 s


def test_the_step_limit_ends_the_episode_as_a_failure():
    env = DrlVoEnv(scenario="plaza", agents=0, max_steps=3)
    env.reset(seed=0)
    outs = [env.step(np.array([-1.0, 0.0])) for _ in range(3)]  # standing still
    assert [o[2] for o in outs] == [False, False, True]
    assert outs[-1][4]["outcome"] == "timeout" and outs[-1][4]["reward_terms"]["goal"] == -20.0


def test_same_seed_same_episode():
    a, b = DrlVoEnv(scenario="plaza", agents=6), DrlVoEnv(scenario="plaza", agents=6)
    xa, _ = a.reset(seed=11)
    xb, _ = b.reset(seed=11)
    np.testing.assert_array_equal(xa, xb)
    for k in range(5):
        action = np.array([0.5, 0.2 * k - 0.4])
        ra, rb = a.step(action), b.step(action)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1]


def test_bad_actions_are_clean_errors(env):
    env.reset(seed=0)
    with pytest.raises(CrowdFMError, match="action"):
        env.step([np.nan, 0.0])
    with pytest.raises(CrowdFMError, match="action"):
        env.step([0.1, 0.2, 0.3])


def test_gymnasium_s_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    check_env(DrlVoEnv(scenario="plaza", agents=2), skip_render_check=True)


def test_the_env_runs_vectorised_over_processes():
    pytest.importorskip("stable_baselines3")
    from crowdfm.train.drl_vo import TrainDrlVoConfig, make_vec_env

    vec = make_vec_env(TrainDrlVoConfig(scenario="plaza", agents=2, envs=2))
    try:
        vec.seed(0)
        obs = vec.reset()
        assert obs.shape == (2, OBS_SIZE)
        obs, rewards, _, infos = vec.step(np.zeros((2, 2), np.float32))
        assert obs.shape == (2, OBS_SIZE) and rewards.shape == (2,) and len(infos) == 2
    finally:
        vec.close()
