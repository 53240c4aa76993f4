"""The crowdsurfer planner through the planner protocol, with a tiny untrained model (the pipeline, not its
quality): CrowdSurfer's command rule against its closed form, the cycle's stages against the model and the
projection called directly, the pedestrian history it keeps, reproducibility, missing weights."""

import math

import numpy as np
import pytest
import torch
from tiny_configs import TINY_CROWDSURFER

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.eval.runner import build_planner
from crowdfm.models.crowdsurfer.checkpoint import save_crowdsurfer
from crowdfm.models.crowdsurfer.model import CrowdSurferModel
from crowdfm.observation import Observation
from crowdfm.planning.base import Planner, available_planners, make_planner
from crowdfm.planning.controller import Controller
from crowdfm.planning.crowdfm_planner import project_candidates
from crowdfm.planning.crowdsurfer_planner import (
    SHIPPED_CROWDSURFER,
    CommandConfig,
    CrowdSurferConfig,
    CrowdSurferPlanner,
    crowdsurfer_command,
)
from crowdfm.trajectory import DEFAULT_BASIS

K = 8


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    torch.manual_seed(0)
    model = CrowdSurferModel(TINY_CROWDSURFER)
    return str(save_crowdsurfer(model, tmp_path_factory.mktemp("cs"), {"stages": ["vqvae", "prior"]}))


def crowded(seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    obs = Observation.empty(velocity=(0.6, 0.0))
    obs.points[:30] = rng.uniform(-4, 4, (30, 2)) + (0, 0)
    obs.points_mask[:30] = np.hypot(*obs.points[:30].T) > 1.0
    obs.peds[:4] = np.c_[rng.uniform(1.5, 5, (4, 2)) * (1, 0.5), rng.normal(size=(4, 2)) * 0.5]
    obs.peds_mask[:4] = True
    return obs


# ---------------------------------------------------------------------------------------------- the command
@pytest.mark.parametrize("speed, angle", [(1.0, 0.0), (0.5, 0.4), (0.8, -1.0)])
def test_command_is_crowdsurfers_rule_on_a_straight_line(speed, angle):
    """A line at `speed` and `angle`: x 0.8, so v = 0.8 speed cos(angle), omega = angle / 0.3 s."""
    coeffs = DEFAULT_BASIS.straight_line(np.zeros(2), speed * np.array([math.cos(angle), math.sin(angle)]))
    v, omega = crowdsurfer_command(coeffs, Observation.empty())
    assert v == pytest.approx(0.8 * speed * math.cos(angle), abs=1e-9)
    assert omega == pytest.approx(angle / 0.3, abs=1e-9)


def test_command_stands_for_a_pedestrian_within_the_stop_distance_on_any_side():
    coeffs = DEFAULT_BASIS.straight_line(np.zeros(2), np.array([0.8, 0.3]))
    free = crowdsurfer_command(coeffs, Observation.empty())
    for where in ([1.0, 0.5], [-1.0, -0.5], [0.0, -1.19]):  # ahead, behind-right (the public node misses it), right
        obs = Observation.empty()
        obs.peds[0, :2], obs.peds_mask[0] = where, True
        v, omega = crowdsurfer_command(coeffs, obs)
        assert v == 0.0 and omega == pytest.approx(free[1] * 1.5), where
    obs = Observation.empty()
    obs.peds[0, :2], obs.peds_mask[0] = [1.25, 0.0], True
    assert crowdsurfer_command(coeffs, obs) == free  # beyond 1.2 m
    obs.peds_mask[0] = False
    obs.peds[1, :2] = [0.1, 0.1]  # a padded slot is no pedestrian
    assert crowdsurfer_command(coeffs, obs) == free
    assert crowdsurfer_command(np.full((2, 11), np.nan), Observation.empty()) == (0.0, 0.0)
    assert crowdsurfer_command(coeffs, Observation.empty(), CommandConfig(scale=0.5))[0] < free[0]


def test_command_config_errors():
    with pytest.raises(ConfigError, match="stop_distance"):
        CommandConfig(stop_distance=0.0)
    with pytest.raises(ConfigError, match="samples"):
        CommandConfig(samples=51)
    with pytest.raises(ConfigError, match="num_samples"):
        CrowdSurferConfig(num_samples=0)


# ---------------------------------------------------------------------------------------------- the planner
def test_registered_and_follows_the_protocol(checkpoint):
    assert "crowdsurfer" in available_planners()
    planner = make_planner("crowdsurfer", checkpoint=checkpoint, num_samples=K)
    assert isinstance(planner, Planner) and planner.name == "crowdsurfer"
    plan = planner.plan(crowded())
    assert plan.candidates.shape[1:] == (2, 11) and len(plan.candidates) in (K, K + 1)  # + the stop when evading
    assert plan.coeffs.shape == (2, 11) and plan.waypoints.shape == (50, 2) and plan.command is not None
    assert np.isfinite(plan.candidates).all() and np.isfinite(plan.command).all()
    assert set(plan.timings) >= {"encode", "prior", "projection", "selection", "total"}
    assert plan.chosen is not None and plan.costs.shape == (len(plan.candidates),)
    v, w = Controller().command(plan)
    assert np.isfinite([v, w]).all()


def test_one_cycle_is_the_model_then_the_projection(checkpoint):
    """The planner's candidates are the model's samples (same generator seed) after the projection with the
    planner's settings; the chosen one is the cheapest collision-free by J."""
    planner = make_planner("crowdsurfer", checkpoint=checkpoint, num_samples=K)
    obs = crowded(1).sanitized()
    planner.history.push(obs.peds, obs.peds_mask)
    window = planner.history.window()
    got, residual = planner.candidates(obs, window, generator=torch.Generator().manual_seed(3))
    raw = planner.model.sample(planner.inputs(obs, window), K, torch.Generator().manual_seed(3))[0]
    want, want_residual = project_candidates(planner.projection, raw, obs, planner.config.safety)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(residual, want_residual)


def test_history_is_kept_per_cycle_and_reset_per_episode(checkpoint):
    planner = make_planner("crowdsurfer", checkpoint=checkpoint, num_samples=K)
    obs = crowded(2)
    for _ in range(11):
        planner.plan(obs)
    present = planner.history.window()[1].any(axis=1)
    np.testing.assert_array_equal(present, [False, False, True, True, True])  # reports 0, 5, 10 cycles ago
    first = planner.plan(obs)
    planner.reset()
    assert not planner.history.window()[1].any()
    again = [planner.plan(obs) for _ in range(12)][-1]
    np.testing.assert_array_equal(again.candidates, first.candidates)  # reseeded: the same draws at the same cycle


def test_missing_weights_is_a_clear_error_and_the_runner_takes_a_checkpoint(checkpoint, tmp_path):
    with pytest.raises(CheckpointError, match="train-crowdsurfer"):
        make_planner("crowdsurfer", checkpoint=str(tmp_path / "none"))
    if not (SHIPPED_CROWDSURFER / "model.safetensors").exists():
        with pytest.raises(CheckpointError, match="ships no CrowdSurfer weights"):
            make_planner("crowdsurfer")
    planner = build_planner("crowdsurfer", {"checkpoint": checkpoint, "num_samples": 4, "command.stop_distance": 0.9})
    assert isinstance(planner, CrowdSurferPlanner) and planner.config.command.stop_distance == 0.9
    with pytest.raises(ConfigError, match="no field"):
        build_planner("crowdsurfer", {"checkpoint": checkpoint, "steps": 3})
