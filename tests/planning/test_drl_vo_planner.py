"""The `drl-vo` planner through the protocol: its command, the inference rules, seeded sampling, the weights, the
runner's 20 Hz and raw sensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.drl_vo import DrlVoActor, save_actor
from crowdfm.observation import Observation
from crowdfm.planning.base import available_planners, make_planner
from crowdfm.planning.controller import Controller
from crowdfm.planning.drl_vo import DrlVoConfig, DrlVoPlanner, action_to_command
from crowdfm.sensors import RawSensors

HOKUYO = {"angle_min": -3 * np.pi / 4, "angle_increment": np.pi / 720}


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """An untrained actor (random weights): the protocol, not the skill, is under test."""
    torch.manual_seed(0)
    directory = tmp_path_factory.mktemp("drl_vo_policy")
    save_actor(DrlVoActor().eval(), directory)
    return str(directory)


def raw(ranges=None, path=((0.0, 0.0), (6.0, 0.0)), people=()) -> RawSensors:
    ranges = np.full(1080, 8.0) if ranges is None else ranges
    return RawSensors(ranges=ranges, range_max=30.0, people=np.asarray(people, float), path=np.asarray(path, float),
                      **HOKUYO)


def test_drl_vo_is_registered_and_runs_at_20_hz():
    assert "drl-vo" in available_planners()
    assert DrlVoPlanner.control_dt == 0.05


def test_action_map_closed_form():
    assert action_to_command([-1, -1], 0.5, 2.0) == (0.0, -2.0)
    assert action_to_command([1, 1], 0.5, 2.0) == (0.5, 2.0)
    assert action_to_command([0, 0], 1.0, 2.0) == (0.5, 0.0)
    assert action_to_command([3, -7], 0.5, 2.0) == (0.5, -2.0)  # clipped to [-1, 1] first


def test_no_weights_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="train-drl-vo"):
        DrlVoPlanner(DrlVoConfig(checkpoint=str(tmp_path)))


def test_the_plan_carries_the_policy_s_command_and_the_controller_applies_it(policy):
    planner = make_planner("drl-vo", config=DrlVoConfig(checkpoint=policy))
    planner.sense(raw())
    plan = planner.plan(Observation.empty())
    v, w = plan.command
    assert 0.0 <= v <= 0.5 and -2.0 <= w <= 2.0
    assert plan.info == {**plan.info, "reason": "policy", "inputs": "raw"}
    assert plan.waypoints.shape == (50, 2) and plan.safe  # an empty scene: the commanded arc is safe
    controller = Controller()
    assert controller.command(plan) == pytest.approx((v, float(np.clip(w, -1.5, 1.5))))
    assert controller.last_reason == "command"
    plan = planner.plan(Observation.empty())  # no sense() before it: built from the Observation
    assert plan.info["inputs"] == "observation"


def test_inference_rules(policy):
    planner = DrlVoPlanner(DrlVoConfig(checkpoint=policy))
    planner.sense(raw(path=((0.0, 0.0), (0.5, 0.3))))  # the subgoal within 0.9 m: stop
    plan = planner.plan(Observation.empty())
    assert plan.command == (0.0, 0.0) and plan.info["reason"] == "goal"
    ranges = np.full(1080, 8.0)
    ranges[540] = 0.35  # straight ahead (beam 540 of DRL-VO's scanner): within 0.4 m in the central 90 degrees
    planner.sense(raw(ranges))
    plan = planner.plan(Observation.empty())
    assert plan.command == (0.0, 0.7) and plan.info["reason"] == "obstacle"
    ranges = np.full(1080, 8.0)
    ranges[200] = 0.35  # at -85 degrees: outside the central 90 degrees, the policy decides
    planner.sense(raw(ranges))
    assert planner.plan(Observation.empty()).info["reason"] == "policy"


def test_actions_are_sampled_from_a_seeded_generator(policy):
    def commands(config, n=5):
        planner = DrlVoPlanner(config)
        out = []
        for _ in range(n):
            planner.sense(raw())
            out.append(planner.plan(Observation.empty()).command)
        return out, planner

    a, planner = commands(DrlVoConfig(checkpoint=policy, seed=3))
    b, _ = commands(DrlVoConfig(checkpoint=policy, seed=3))
    c, _ = commands(DrlVoConfig(checkpoint=policy, seed=4))
    assert a == b and a != c and len(set(a)) > 1  # sampled: the same scene gives different actions
    planner.reset()  # re-seeded
    planner.sense(raw())
    assert planner.plan(Observation.empty()).command == a[0]
    mean, _ = commands(DrlVoConfig(checkpoint=policy, deterministic=True))
    assert len(set(mean)) == 1


def test_the_max_speed_flag(policy):
    planner = DrlVoPlanner(DrlVoConfig(checkpoint=policy, max_speed=1.0, deterministic=True))
    slow = DrlVoPlanner(DrlVoConfig(checkpoint=policy, deterministic=True))
    planner.sense(raw())
    slow.sense(raw())
    v_fast, v_slow = planner.plan(Observation.empty()).command[0], slow.plan(Observation.empty()).command[0]
    assert v_fast == pytest.approx(2 * v_slow)
    with pytest.raises(ConfigError, match="max_speed"):
        DrlVoConfig(max_speed=0.0)


def test_the_runner_drives_drl_vo_at_20_hz_with_raw_sensors(policy, monkeypatch):
    from crowdfm.eval.runner import RunSpec, build_planner, simulate_episode

    spec = RunSpec(planner="drl-vo", planner_config={"checkpoint": policy}, scenario="corridor", scenario_dir=None,
                   agents=2, start=None, goal=None, time_limit=1.0, seed=0)
    assert spec.world_config().control_dt == pytest.approx(0.05) and spec.world_config().dt == pytest.approx(0.025)
    planner = build_planner("drl-vo", {"checkpoint": policy})  # buildable by a config field with no shipped weights
    seen = []
    sense = planner.sense
    monkeypatch.setattr(planner, "sense", lambda s: (seen.append(s), sense(s)))
    trace = simulate_episode(spec.build_world(), planner, 0)
    assert np.allclose(np.diff(trace.plan_t), 0.05)
    assert len(seen) == len(trace.plan_t) and seen[0].ranges.shape == (1080,)


def test_the_shipped_policy_drives_through_the_empty_corridor():
    """The shipped policy's skill, not only its protocol: the corridor without people, DRL-VO's sampled actions."""
    from crowdfm.eval.runner import RunSpec, build_planner, simulate_episode
    from crowdfm.planning.drl_vo import shipped_weights

    assert (shipped_weights() / "model.safetensors").is_file() and (shipped_weights() / "config.json").is_file()
    spec = RunSpec(planner="drl-vo", planner_config={}, scenario="corridor", scenario_dir=None, agents=0, start=None,
                   goal=None, time_limit=40.0, seed=0)
    trace = simulate_episode(spec.build_world(), build_planner("drl-vo", {}), 0)
    assert trace.outcome == "success"
