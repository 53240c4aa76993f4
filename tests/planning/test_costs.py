"""Costs (planning/costs.py) and obstacle sets (planning/obstacles.py) against plain loop references."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning import costs
from crowdfm.planning.obstacles import build_obstacles, nearest_rows, predict


def scene(seed, B=4, O=5, N=7, shared=True):
    """Random positions (B, N, 2), obstacles over time (B|1, O, N, 2), mask, radii; float64."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-2, 2, size=(B, N, 2))
    obs = rng.uniform(-2, 2, size=(1 if shared else B, O, N, 2))
    mask = rng.random((1 if shared else B, O)) < 0.7
    radii = rng.uniform(0, 0.5, size=O)
    return torch.tensor(positions), torch.tensor(obs), torch.tensor(mask), torch.tensor(radii)


def loop_pairs(positions, obs, mask):
    """Yield (b, m, k, distance) over active obstacles, with a slow Python loop."""
    B, N, _ = positions.shape
    for b in range(B):
        for m in range(obs.shape[1]):
            if not mask[min(b, mask.shape[0] - 1), m]:
                continue
            for k in range(N):
                o = obs[min(b, obs.shape[0] - 1), m, k]
                yield b, m, k, math.hypot(positions[b, k, 0] - o[0], positions[b, k, 1] - o[1])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), shared=st.booleans(), O=st.integers(0, 5), robot=st.floats(0.1, 0.5))
def test_collision_cost_and_clearance_match_loops(seed, shared, O, robot):
    positions, obs, mask, radii = scene(seed, O=O, shared=shared)
    P, Ob, Ma, R = (t.numpy() for t in (positions, obs, mask, radii))
    sq = np.zeros(len(P))
    clear = np.full(len(P), np.inf)
    for b, m, k, dist in loop_pairs(P, Ob, Ma):
        a = robot + R[m]
        sq[b] += max(0.0, 1 - dist**2 / a**2) ** 2
        clear[b] = min(clear[b], dist - a)
    np.testing.assert_allclose(costs.collision_cost(positions, obs, mask, radii, robot).numpy(), np.sqrt(sq), atol=1e-12)
    np.testing.assert_allclose(costs.min_clearance(positions, obs, mask, radii, robot).numpy(), clear, atol=1e-12)
    free = costs.is_collision_free(positions, obs, mask, radii, robot, tolerance=0.05).numpy()
    np.testing.assert_array_equal(free, clear >= -0.05)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), shared=st.booleans(), O=st.integers(0, 5), d_safe=st.floats(0.1, 2.0))
def test_guidance_cost_matches_loop(seed, shared, O, d_safe):
    positions, obs, mask, _ = scene(seed, O=O, shared=shared)
    P, Ob, Ma = (t.numpy() for t in (positions, obs, mask))
    nearest = np.full(P.shape[:2], np.inf)
    for b, m, k, dist in loop_pairs(P, Ob, Ma):
        nearest[b, k] = min(nearest[b, k], dist**2)
    expected = np.maximum(0.0, d_safe**2 - nearest).mean(axis=1)
    np.testing.assert_allclose(costs.guidance_cost(positions, obs, mask, d_safe).numpy(), expected, atol=1e-12)


def test_guidance_gradient_matches_finite_differences():
    positions, obs, mask, _ = scene(1, B=2, O=4, N=6)
    mask[:] = True
    positions.requires_grad_(True)
    costs.guidance_cost(positions, obs, mask, 1.5).sum().backward()
    grad = positions.grad.clone()
    assert grad.abs().sum() > 0
    eps = 1e-6
    for idx in [(0, 0, 0), (0, 3, 1), (1, 5, 0), (1, 2, 1)]:
        p = positions.detach().clone()
        p[idx] += eps
        up = costs.guidance_cost(p, obs, mask, 1.5).sum()
        p[idx] -= 2 * eps
        down = costs.guidance_cost(p, obs, mask, 1.5).sum()
        assert grad[idx].item() == pytest.approx(((up - down) / (2 * eps)).item(), abs=1e-6)


def test_guidance_gradient_is_finite_with_masked_and_without_obstacles():
    positions, obs, mask, _ = scene(2, O=3)
    mask[:] = False
    for o, m in ((obs, mask), (obs[:, :0], mask[:, :0])):
        p = positions.clone().requires_grad_(True)
        loss = costs.guidance_cost(p, o, m, 1.0)
        loss.sum().backward()
        assert torch.all(loss == 0) and torch.all(p.grad == 0)


def test_collision_free_without_obstacles():
    positions = torch.zeros(3, 5, 2)
    empty = torch.zeros(1, 0, 5, 2)
    none = torch.zeros(1, 0, dtype=bool)
    assert torch.all(costs.min_clearance(positions, empty, none, torch.zeros(0), 0.3) == float("inf"))
    assert torch.all(costs.is_collision_free(positions, empty, none, torch.zeros(0), 0.3))
    assert torch.all(costs.collision_cost(positions, empty, none, torch.zeros(0), 0.3) == 0)


def test_goal_smoothness_and_path_deviation_match_loops():
    rng = np.random.default_rng(3)
    B, N = 3, 8
    positions = rng.normal(size=(B, N, 2))
    acc = rng.normal(size=(B, N, 2))
    path = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [3.0, 3.0]])
    target = np.array([1.0, -1.0])

    def seg_dist(p, a, b):
        d = b - a
        u = min(1.0, max(0.0, float(np.dot(p - a, d) / np.dot(d, d))))
        return float(np.linalg.norm(p - a - u * d))

    dev = [np.mean([min(seg_dist(positions[b, k], path[s], path[s + 1]) for s in range(3)) for k in range(N)])
           for b in range(B)]
    smooth = [math.sqrt(sum(acc[b, k, 0] ** 2 for k in range(N))) + math.sqrt(sum(acc[b, k, 1] ** 2 for k in range(N)))
              for b in range(B)]
    goal = [math.dist(positions[b, -1], target) for b in range(B)]
    t = torch.tensor
    np.testing.assert_allclose(costs.path_deviation(t(positions), t(path)).numpy(), dev, atol=1e-12)
    np.testing.assert_allclose(costs.smoothness_cost(t(acc)).numpy(), smooth, atol=1e-12)
    np.testing.assert_allclose(costs.goal_cost(t(positions), t(target)).numpy(), goal, atol=1e-12)
    point = costs.path_deviation(t(positions), t(path[:1])).numpy()
    np.testing.assert_allclose(point, np.linalg.norm(positions, axis=-1).mean(axis=1), atol=1e-12)


# -------------------------------------------------------------------------------------------------- obstacles


def observation(points, peds, num_points=8, num_peds=3):
    obs = Observation.empty(num_points=num_points, num_peds=num_peds)
    obs.points[: len(points)] = np.reshape(points, (-1, 2))
    obs.points_mask[: len(points)] = True
    obs.peds[: len(peds)] = np.reshape(peds, (-1, 4))
    obs.peds_mask[: len(peds)] = True
    return obs


def test_build_obstacles_keeps_nearest_rows_then_peds():
    obs = observation([[3.0, 0.0], [1.0, 0.0], [0.0, 2.0], [-0.5, 0.0]], [[1.0, 1.0, 0.5, 0.0]])
    obs.points[6] = [0.1, 0.0]  # a padded slot with a value: must stay masked out
    s = build_obstacles(obs, num_static=3, point_radius=0.1, ped_radius=0.35, dtype=torch.float64)
    assert s.num_static == 3 and s.states.shape == (6, 4)
    np.testing.assert_allclose(s.states[:3, :2].numpy(), [[-0.5, 0.0], [1.0, 0.0], [0.0, 2.0]])
    assert torch.all(s.states[:3, 2:] == 0)
    np.testing.assert_array_equal(s.mask.numpy(), [True, True, True, True, False, False])
    np.testing.assert_allclose(s.radii.numpy(), [0.1, 0.1, 0.1, 0.35, 0.35, 0.35])
    np.testing.assert_allclose(s.states[3].numpy(), [1.0, 1.0, 0.5, 0.0])


def test_build_obstacles_keeps_nearest_peds():
    obs = observation([], [[3.0, 0.0, 0.1, 0.0], [1.0, 0.0, 0.2, 0.0], [0.0, -2.0, 0.3, 0.0]])
    s = build_obstacles(obs, num_static=0, num_dynamic=2)
    assert s.states.shape == (2, 4) and s.num_static == 0
    np.testing.assert_allclose(s.states.numpy(), [[1.0, 0.0, 0.2, 0.0], [0.0, -2.0, 0.3, 0.0]])


def test_build_obstacles_pads_and_batches():
    a = observation([[1.0, 0.0]], [])
    b = observation([[2.0, 0.0], [0.5, 0.5]], [[0.0, 1.0, 0.0, -1.0]])
    s = build_obstacles([a, b], num_static=4)
    assert s.states.shape == (2, 7, 4) and s.mask.shape == (2, 7) and s.radii.shape == (2, 7)
    np.testing.assert_array_equal(s.mask[0].numpy(), [True, False, False, False, False, False, False])
    np.testing.assert_array_equal(s.mask[1, :4].numpy(), [True, True, False, False])
    assert torch.all(s.states[~s.mask] == 0)
    full = build_obstacles(a)
    assert full.num_static == 8


def test_build_obstacles_masks_non_finite_and_rejects_bad_robot_state():
    obs = observation([[1.0, 0.0], [np.nan, 0.0]], [[np.inf, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    s = build_obstacles(obs, num_static=2)
    np.testing.assert_array_equal(s.mask.numpy(), [True, False, True, False, False])  # real tracks first
    assert torch.isfinite(s.states).all()
    obs.velocity[0] = np.nan
    with pytest.raises(CrowdFMError, match="velocity"):
        build_obstacles(obs)


def test_nearest_rows_matches_sort():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(30, 2)).astype(np.float32)
    mask = rng.random(30) < 0.5
    out, out_mask = nearest_rows(pts, mask, 10)
    real = pts[mask][np.argsort(np.linalg.norm(pts[mask], axis=1))][:10]
    assert out_mask.sum() == min(10, mask.sum())
    np.testing.assert_allclose(out[out_mask], real)


def test_predict_is_constant_velocity():
    states = torch.tensor([[[1.0, 2.0, 0.5, -1.0], [0.0, 0.0, 0.0, 0.0]]])
    times = torch.tensor([0.0, 1.0, 2.5])
    xy = predict(states, times)
    assert xy.shape == (1, 2, 3, 2)
    torch.testing.assert_close(xy[0, 0], torch.tensor([[1.0, 2.0], [1.5, 1.0], [2.25, -0.5]]))
    torch.testing.assert_close(xy[0, 1], torch.zeros(3, 2))
