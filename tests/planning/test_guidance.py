"""Collision guidance of the flow sampler: its hinge against a plain loop, its closed-form gradient against
autograd and finite differences, and its effect on samples of an (untrained) flow."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError
from crowdfm.models.flow import FlowModel, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.models.normalizer import Normalizer
from crowdfm.observation import Observation
from crowdfm.planning.guidance import CollisionGuidance, GuidanceConfig
from crowdfm.planning.obstacles import build_obstacles
from crowdfm.planning.selection import Clearance, SafetyModel
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS

from tiny_configs import TINY_FLOW


def scene(points=((2.0, 0.0), (2.0, 0.2), (2.0, -0.2)), peds=((3.5, 0.5, 0.0, -0.1),)) -> Observation:
    obs = Observation.empty(goal=(5.0, 0.0))
    obs.points[: len(points)] = points
    obs.points_mask[: len(points)] = True
    obs.peds[: len(peds)] = peds
    obs.peds_mask[: len(peds)] = True
    return obs


def guidance_for(observations, d_point=0.8, d_ped=0.8, scale=100.0, dtype=torch.float32) -> CollisionGuidance:
    """Guidance against the observations' obstacles (batched) with one required distance for points, one for
    pedestrians (robot radius 0.3 inside them)."""
    obstacles = build_obstacles(observations, dtype=dtype)
    safety = SafetyModel(ped_radius=0.0, point_radius=0.0, guidance=Clearance(ped=d_ped - 0.3, point=d_point - 0.3))
    distance = safety.distance(obstacles, "guidance", RobotSpec(radius=0.3))
    return CollisionGuidance(GuidanceConfig(scale=scale), obstacles, distance)


def loop_hinge(coeffs: np.ndarray, obs: Observation, d_point: float, d_ped: float) -> float:
    """Slow reference: mean_k max(0, max_m (d_m^2 - ||p_k - o_m(t_k)||^2))."""
    pos = DEFAULT_BASIS.positions(coeffs)
    total = 0.0
    for k, t in enumerate(DEFAULT_BASIS.times):
        worst = 0.0
        for p, m in zip(obs.points, obs.points_mask):
            if m:
                worst = max(worst, d_point**2 - float(np.sum((pos[k] - p) ** 2)))
        for q, m in zip(obs.peds, obs.peds_mask):
            if m:
                worst = max(worst, d_ped**2 - float(np.sum((pos[k] - (q[:2] + q[2:] * t)) ** 2)))
        total += worst
    return total / len(DEFAULT_BASIS.times)


@pytest.mark.parametrize("d_point, d_ped", [(0.8, 0.8), (0.5, 1.1)])
def test_guidance_cost_matches_loop_and_handles_empty_scenes(d_point, d_ped):
    rng = np.random.default_rng(4)
    observations = [scene(), Observation.empty()]
    guidance = guidance_for(observations, d_point, d_ped)
    line = DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))
    coeffs = line + rng.normal(size=(2, 3, 2, 11)) * 0.2  # (B, K, 2, 11)
    cost = guidance.cost(torch.as_tensor(coeffs, dtype=torch.float32))
    assert cost.shape == (2, 3)
    for k in range(3):
        want = loop_hinge(coeffs[0, k], observations[0], d_point, d_ped)
        assert float(cost[0, k]) == pytest.approx(want, rel=1e-4, abs=1e-6)
    assert cost[1].eq(0).all()
    assert cost[0].gt(0).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), d_point=st.floats(0.3, 1.2), d_ped=st.floats(0.3, 1.2))
def test_guidance_cost_matches_loop_on_random_scenes(seed, d_point, d_ped):
    rng = np.random.default_rng(seed)
    obs = scene(points=rng.uniform(-1, 4, size=(5, 2)), peds=np.c_[rng.uniform(0, 4, (3, 2)), rng.normal(0, 1, (3, 2))])
    guidance = guidance_for([obs], d_point, d_ped, dtype=torch.float64)
    coeffs = DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0)) + rng.normal(size=(1, 2, 2, 11)) * 0.3
    cost = guidance.cost(torch.as_tensor(coeffs, dtype=torch.float64))
    for k in range(2):
        assert float(cost[0, k]) == pytest.approx(loop_hinge(coeffs[0, k], obs, d_point, d_ped), rel=1e-9, abs=1e-12)


def normalizer64() -> Normalizer:
    norm = Normalizer().double()
    norm.xi_mean.copy_(torch.as_tensor(DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))))
    norm.xi_std.fill_(0.3)
    return norm


def test_guidance_gradient_matches_finite_differences():
    guidance = guidance_for([scene()], 0.8, 1.0, dtype=torch.float64)
    norm = normalizer64()
    z = torch.randn((2, 2, 11), generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.3
    grad = guidance.gradient(z, norm, 2)
    f = lambda zz: float(guidance.cost(norm.denormalize_xi(zz).unflatten(0, (1, 2))).sum())  # noqa: E731
    eps = 1e-6
    for idx in [(0, 0, 5), (1, 1, 4), (0, 1, 7), (1, 0, 10)]:
        dz = torch.zeros_like(z)
        dz[idx] = eps
        assert float(grad[idx]) == pytest.approx((f(z + dz) - f(z - dz)) / (2 * eps), rel=1e-4, abs=1e-8)


@pytest.mark.parametrize("scenes", ["batched", "single", "single_empty"])
def test_closed_form_guidance_gradient_equals_autograd(scenes):
    """Batched obstacle sets (masked slots at inf) and one set (only its active slots kept)."""
    observations = {"batched": [scene(), Observation.empty()], "single": [scene()],
                    "single_empty": [Observation.empty()]}[scenes]
    B = len(observations)
    guidance = guidance_for(observations, 0.8, 0.9, dtype=torch.float64)
    norm = normalizer64()
    z = torch.randn((B * 5, 2, 11), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    closed, auto = guidance.gradient(z, norm, 5), guidance.gradient_autograd(z, norm, 5)
    torch.testing.assert_close(closed, auto, rtol=1e-9, atol=1e-12)
    if scenes != "single_empty":
        assert closed[:5].abs().sum() > 0  # the scene pushes
    if scenes != "single":
        assert closed[-5:].abs().sum() == 0  # the empty scene pushes nothing


def test_guidance_lowers_collision_cost_of_samples():
    """A flow (untrained network, data mean through the obstacles) sampled with and without guidance; the
    correction the sampler subtracts is scale times the gradient."""
    torch.manual_seed(0)
    model = FlowModel(TINY_FLOW).eval()
    model.normalizer.xi_mean.copy_(torch.as_tensor(DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))))
    model.normalizer.xi_std.fill_(0.3)
    context = model.encode(observation_batch([scene()]))
    guidance = guidance_for([scene()], scale=300.0)
    plain = sample(model, context, 32, generator=torch.Generator().manual_seed(1))
    guided = sample(model, context, 32, generator=torch.Generator().manual_seed(1), guidance=guidance)
    assert float(guidance.cost(guided).mean()) < 0.5 * float(guidance.cost(plain).mean())
    z = torch.randn((4, 2, 11), generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(guidance(z, model.normalizer, 4), 300.0 * guidance.gradient(z, model.normalizer, 4))


def test_guidance_config_rejects_bad_values():
    for field, value in [("scale", -1.0), ("scale", float("nan")), ("max_points", -1), ("max_points", True)]:
        with pytest.raises(ConfigError, match=f"GuidanceConfig.{field}"):
            GuidanceConfig(**{field: value})


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10**6), batch=st.integers(1, 3), draws=st.integers(1, 6), points=st.integers(0, 12),
       peds=st.integers(0, 4), d_point=st.floats(0.3, 1.2), d_ped=st.floats(0.3, 1.2))
def test_closed_form_guidance_gradient_equals_autograd_on_random_scenes(seed, batch, draws, points, peds, d_point,
                                                                        d_ped):
    rng = np.random.default_rng(seed)
    observations = [scene(points=rng.uniform([0, -2], [4, 2], (points, 2)),
                          peds=np.concatenate([rng.uniform([0, -2], [4, 2], (peds, 2)), rng.normal(0, 0.5, (peds, 2))], 1))
                    for _ in range(batch)]
    guidance = guidance_for(observations, d_point, d_ped, dtype=torch.float64)
    norm = normalizer64()
    z = torch.as_tensor(rng.normal(0, 1, (batch * draws, 2, 11)))
    torch.testing.assert_close(guidance.gradient(z, norm, draws), guidance.gradient_autograd(z, norm, draws),
                               rtol=1e-9, atol=1e-12)
