"""The "cem" planner on hand-built observations."""

import numpy as np
import pytest
import torch

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, make_planner
from crowdfm.planning.cem import CEMConfig, CEMPlanner
from crowdfm.trajectory import DEFAULT_BASIS as BASIS


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def scene(points=(), peds=(), goal=(8.0, 0.0), velocity=(0.5, 0.0)):
    obs = Observation.empty(goal=goal, velocity=velocity)
    points, peds = np.reshape(points, (-1, 2)), np.reshape(peds, (-1, 4))
    obs.points[: len(points)], obs.points_mask[: len(points)] = points, True
    obs.peds[: len(peds)], obs.peds_mask[: len(peds)] = peds, True
    return obs


def wall(x=2.5, half_width=1.0, n=20):
    return np.stack([np.full(n, x), np.linspace(-half_width, half_width, n)], axis=1)


def clearance(coeffs, points=(), peds=()):
    """Smallest centre distance of the trajectory to points (static) and peds (constant velocity)."""
    pos = BASIS.positions(coeffs)  # (N, 2)
    d = [np.inf]
    for p in np.reshape(points, (-1, 2)):
        d.append(np.linalg.norm(pos - p, axis=1).min())
    for q in np.reshape(peds, (-1, 4)):
        d.append(np.linalg.norm(pos - (q[:2] + q[2:] * BASIS.times[:, None]), axis=1).min())
    return min(d)


def test_registered_and_presets():
    assert isinstance(make_planner("cem", config="fast"), CEMPlanner)
    assert CEMConfig.preset("priest").num_elites == 80
    with pytest.raises(ConfigError, match="preset"):
        CEMConfig.preset("slowest")


def test_open_space_heads_to_subgoal_within_bounds():
    planner = CEMPlanner("fast")
    obs = scene(goal=(3.0, 4.0), velocity=(0.5, 0.0))  # subgoal up and to the left
    plan = planner.plan(obs)
    assert isinstance(plan, Plan) and plan.safe
    assert plan.candidates.shape == (24, 2, 11) and plan.costs.shape == (24,) and plan.chosen == 0
    end = plan.waypoints[-1]
    heading = obs.heading
    assert end @ heading > 2.5  # progress towards the subgoal
    assert abs(end[0] * heading[1] - end[1] * heading[0]) < 0.7  # near the reference line
    np.testing.assert_allclose(plan.waypoints[0], [0, 0], atol=1e-4)
    np.testing.assert_allclose(BASIS.velocities(plan.coeffs)[0], [0.5, 0.0], atol=1e-4)
    speed = np.linalg.norm(BASIS.velocities(plan.coeffs), axis=1)
    acc = np.linalg.norm(BASIS.accelerations(plan.coeffs), axis=1)
    assert speed.max() < 1.1 and acc.max() < 1.2
    assert {"projection", "scoring", "total"} <= set(plan.timings)


def test_wall_ahead_is_avoided():
    points = wall()
    plan = CEMPlanner("fast").plan(scene(points))
    assert plan.safe
    n_free = plan.info["num_collision_free"]
    assert n_free >= 10
    for c in plan.candidates[:n_free]:
        assert clearance(c, points) >= 0.3 - 1e-3
    assert plan.waypoints[-1, 0] > 3.0  # it goes around, it does not stop in front


def test_crossing_pedestrian_keeps_clearance():
    peds = [[3.0, -3.0, 0.0, 1.0]]  # crosses the path from the right at 1 m/s
    plan = CEMPlanner("fast").plan(scene(peds=peds))
    assert plan.safe
    assert clearance(plan.coeffs, peds=peds) > 0.55


def test_boxed_in_is_unsafe():
    ring = 0.55 * np.stack([np.cos(a := np.linspace(0, 2 * np.pi, 60, endpoint=False)), np.sin(a)], axis=1)
    planner = CEMPlanner("fast")
    plan = planner.plan(scene(ring, velocity=(1.0, 0.0)))
    assert not plan.safe
    assert plan.info["num_collision_free"] == 0


def test_seeded_determinism_and_reset():
    obs = scene(wall(), peds=[[4.0, 1.5, 0.0, -0.5]])
    a, b = CEMPlanner("fast"), CEMPlanner("fast")
    p1, p2 = a.plan(obs), b.plan(obs)
    np.testing.assert_array_equal(p1.candidates, p2.candidates)
    second = a.plan(obs)  # warm start now in play
    assert second.info["warm_start"]
    a.reset()
    np.testing.assert_array_equal(a.plan(obs).candidates, p1.candidates)
    other = CEMPlanner(CEMConfig.preset("fast", seed=1)).plan(obs)
    assert not np.array_equal(other.candidates, p1.candidates)


def test_warm_start_shift_reproduces_a_straight_plan():
    """A straight constant-speed plan shifted by dt is the same line (start at 0, speed unchanged)."""
    planner = CEMPlanner("fast")
    line = BASIS.straight_line([0.0, 0.0], [0.8, 0.0])
    shifted = planner._shift(line)
    pos = BASIS.positions(shifted)
    np.testing.assert_allclose(pos[:40], BASIS.positions(line)[:40], atol=0.02)
    rotated = planner._shift(BASIS.straight_line([0.0, 0.0], [0.0, 0.8]))  # heading +y becomes +x
    np.testing.assert_allclose(BASIS.positions(rotated)[:40], BASIS.positions(line)[:40], atol=0.02)


def test_non_finite_observation():
    obs = scene(wall())
    obs.points[0] = np.nan  # a NaN LiDAR return is masked out
    obs.peds[3] = [np.inf, 0, 0, 0]
    obs.peds_mask[3] = True
    assert CEMPlanner("fast").plan(obs).safe
    obs.velocity[0] = np.nan
    with pytest.raises(CrowdFMError, match="velocity"):
        CEMPlanner("fast").plan(obs)


def test_expert_modes_are_distinct_and_collision_free():
    points = wall(x=2.0, half_width=0.5, n=12)
    planner = CEMPlanner("fast")
    coeffs, J, residuals = planner.expert_modes(scene(points), max_modes=4, min_distance=0.3)
    assert 2 <= len(coeffs) <= 4 and coeffs.shape[1:] == (2, 11)
    assert np.all(np.diff(J) >= 0) and residuals.shape == J.shape
    pos = BASIS.positions(coeffs)
    for i in range(len(coeffs)):
        assert clearance(coeffs[i], points) >= 0.3 - 1e-3
        for j in range(i):
            assert np.linalg.norm(pos[i] - pos[j], axis=1).mean() >= 0.3
    assert planner._previous is None  # the warm start is untouched
    with pytest.raises(ConfigError, match="max_modes"):
        planner.expert_modes(scene(points), max_modes=0)


@pytest.mark.parametrize("field,value", [("num_samples", 0), ("num_elites", 500), ("temperature", 0.0),
                                         ("mean_rate", 1.5), ("cost", 1.0), ("oversample", 0)])
def test_config_validation(field, value):
    with pytest.raises(ConfigError, match=field):
        CEMConfig(**{field: value})
