"""CFM loss, OT coupling, Euler sampler and collision guidance, against closed forms and plain loops."""

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.flow import (
    CollisionGuidance, Context, FlowModel, FlowModelConfig, GuidanceConfig, cfm_loss, conditional_path,
    ot_permutation, sample,
)
from crowdfm.models.inputs import observation_batch
from crowdfm.models.normalizer import Normalizer
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation
from crowdfm.trajectory import DEFAULT_BASIS

TINY = FlowModelConfig(encoder=EncoderConfig(d_model=16, point_hidden=16, fusion_layers=1), unet=UNetConfig(channels=(16, 32), time_dim=8))


class FieldModel(nn.Module):
    """A model with a known vector field: context = batch["ctx"] (B, D), v = field(z, tau, pooled)."""

    def __init__(self, field, dtype=torch.float64):
        super().__init__()
        self.normalizer = Normalizer().to(dtype)
        self.field = field

    def encode(self, batch):
        return Context(tokens=batch["ctx"][:, None], pooled=batch["ctx"])

    def velocity(self, z, tau, context):
        return self.field(z, torch.as_tensor(tau, dtype=z.dtype), context.pooled)


def test_conditional_path_closed_form():
    xi0, xi1, tau = torch.zeros(2, 2, 11), torch.ones(2, 2, 11), torch.tensor([0.25, 1.0])
    xt, u = conditional_path(xi0, xi1, tau)
    torch.testing.assert_close(xt[0], torch.full((2, 11), 0.25))
    torch.testing.assert_close(xt[1], xi1[1])
    torch.testing.assert_close(u, xi1 - xi0)


def test_loss_equals_hand_computed_value_for_identity_field():
    """v(z) = z gives residual (1-tau) xi0 + tau xi1 - (xi1 - xi0) = (2 - tau) xi0 - (1 - tau) xi1."""
    model = FieldModel(lambda z, tau, ctx: z)
    xi1 = torch.linspace(-1, 1, 22, dtype=torch.float64).reshape(1, 2, 11)
    loss = cfm_loss(model, {"xi": xi1, "ctx": torch.zeros(1, 3, dtype=torch.float64)}, torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the documented draw order: xi0, then tau
    xi0 = torch.randn((1, 2, 11), generator=g, dtype=torch.float64)
    tau = float(torch.rand(1, generator=g, dtype=torch.float64))
    want = (((2 - tau) * xi0 - (1 - tau) * xi1) ** 2).mean()
    torch.testing.assert_close(loss, want)


@pytest.mark.parametrize("coupling", ["independent", "ot"])
def test_exact_field_of_point_masses_has_zero_loss(coupling):
    """Each context b has a single target xi1_b; its exact field is (xi1_b - z) / (1 - tau). The loss is 0
    only if every target stays paired with its own context (OT must permute the noise, not the data)."""
    rng = np.random.default_rng(0)
    targets = torch.as_tensor(rng.normal(size=(8, 2, 11)) * 3)
    model = FieldModel(lambda z, tau, ctx: (ctx.reshape(-1, 2, 11) - z) / (1 - tau.reshape(-1, 1, 1)))
    batch = {"xi": targets, "ctx": targets.flatten(1)}
    loss = cfm_loss(model, batch, torch.Generator().manual_seed(1), coupling)
    assert float(loss) < 1e-12
    shuffled = {"xi": targets, "ctx": targets.flatten(1)[torch.roll(torch.arange(8), 1)]}  # a broken pairing
    assert float(cfm_loss(model, shuffled, torch.Generator().manual_seed(1), coupling)) > 1.0


def test_ot_loss_is_the_minimum_matching_cost():
    """With v = 0 the loss is the mean squared noise-data distance of the pairing: OT gives the minimum."""
    model = FieldModel(lambda z, tau, ctx: torch.zeros_like(z))
    xi1 = torch.as_tensor(np.random.default_rng(2).normal(size=(4, 2, 11)) * 2)
    batch = {"xi": xi1, "ctx": torch.zeros(4, 1, dtype=torch.float64)}
    ot = cfm_loss(model, batch, torch.Generator().manual_seed(5), "ot")
    indep = cfm_loss(model, batch, torch.Generator().manual_seed(5), "independent")
    xi0 = torch.randn((4, 2, 11), generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    best = min(float(((xi1 - xi0[list(p)]) ** 2).mean()) for p in itertools.permutations(range(4)))
    assert float(ot) == pytest.approx(best, rel=1e-9)
    assert float(ot) <= float(indep) + 1e-12


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 5), st.integers(0, 10_000))
def test_ot_permutation_matches_brute_force(batch, seed):
    g = torch.Generator().manual_seed(seed)
    xi0, xi1 = torch.randn(batch, 2, 11, generator=g), torch.randn(batch, 2, 11, generator=g) * 2
    perm = ot_permutation(xi0, xi1)
    assert sorted(perm.tolist()) == list(range(batch))
    cost = lambda p: float(((xi0[list(p)] - xi1) ** 2).sum())  # noqa: E731
    assert cost(perm.tolist()) == pytest.approx(min(cost(p) for p in itertools.permutations(range(batch))), rel=1e-5)


def test_ot_pairs_known_clusters():
    """Two data points at +-5 and noise at +-1 (in the wrong order): OT swaps the noise."""
    xi1 = torch.stack([torch.full((2, 11), 5.0), torch.full((2, 11), -5.0)])
    xi0 = torch.stack([torch.full((2, 11), -1.0), torch.full((2, 11), 1.0)])
    assert ot_permutation(xi0, xi1).tolist() == [1, 0]


def test_euler_integrates_a_constant_field_exactly():
    c = torch.linspace(-2, 2, 22, dtype=torch.float64).reshape(2, 11)
    model = FieldModel(lambda z, tau, ctx: c.expand_as(z).clone())
    model.normalizer.xi_mean.fill_(0.5)
    model.normalizer.xi_std.fill_(2.0)
    context = Context(torch.zeros(3, 1, 4, dtype=torch.float64), torch.zeros(3, 4, dtype=torch.float64))
    out = sample(model, context, 4, steps=7, generator=torch.Generator().manual_seed(9))
    z0 = torch.randn((12, 2, 11), generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    assert out.shape == (3, 4, 2, 11)
    torch.testing.assert_close(out, ((z0 + c) * 2.0 + 0.5).reshape(3, 4, 2, 11))


def test_euler_steps_a_time_dependent_field():
    """dz/dtau = tau: Euler with S steps gives z0 + sum_s (s/S)(1/S) = z0 + (S-1)/(2S)."""
    model = FieldModel(lambda z, tau, ctx: torch.ones_like(z) * tau)
    context = Context(torch.zeros(1, 1, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64))
    out = sample(model, context, 2, steps=4, generator=torch.Generator().manual_seed(0))
    z0 = torch.randn((2, 2, 11), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(out[0], z0 + 3 / 8)


def scene(points=((2.0, 0.0), (2.0, 0.2), (2.0, -0.2)), peds=((3.5, 0.5, 0.0, -0.1),)) -> Observation:
    obs = Observation.empty(goal=(5.0, 0.0))
    obs.points[: len(points)] = points
    obs.points_mask[: len(points)] = True
    obs.peds[: len(peds)] = peds
    obs.peds_mask[: len(peds)] = True
    return obs


def loop_hinge(coeffs: np.ndarray, obs: Observation, d_safe: float) -> float:
    """Slow reference: mean_k max(0, d_safe^2 - min_m ||p_k - o_m(t_k)||^2)."""
    pos = DEFAULT_BASIS.positions(coeffs)
    total = 0.0
    for k, t in enumerate(DEFAULT_BASIS.times):
        best = np.inf
        for p, m in zip(obs.points, obs.points_mask):
            if m:
                best = min(best, float(np.sum((pos[k] - p) ** 2)))
        for q, m in zip(obs.peds, obs.peds_mask):
            if m:
                best = min(best, float(np.sum((pos[k] - (q[:2] + q[2:] * t)) ** 2)))
        total += max(0.0, d_safe**2 - best)
    return total / len(DEFAULT_BASIS.times)


def test_guidance_cost_matches_loop_and_handles_empty_scenes():
    rng = np.random.default_rng(4)
    observations = [scene(), Observation.empty()]
    inputs = observation_batch(observations)
    guidance = CollisionGuidance(GuidanceConfig(d_safe=0.8), inputs)
    line = DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))
    coeffs = line + rng.normal(size=(2, 3, 2, 11)) * 0.2  # (B, K, 2, 11)
    cost = guidance.cost(torch.as_tensor(coeffs, dtype=torch.float32))
    assert cost.shape == (2, 3)
    for k in range(3):
        assert float(cost[0, k]) == pytest.approx(loop_hinge(coeffs[0, k], observations[0], 0.8), rel=1e-4, abs=1e-6)
    assert cost[1].eq(0).all()
    assert cost[0].gt(0).all()


def test_guidance_gradient_matches_finite_differences():
    inputs = {k: v.double() if v.is_floating_point() else v for k, v in observation_batch([scene()]).items()}
    guidance = CollisionGuidance(GuidanceConfig(d_safe=0.8), inputs)
    norm = Normalizer().double()
    norm.xi_mean.copy_(torch.as_tensor(DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))))
    norm.xi_std.fill_(0.3)
    z = torch.randn((2, 2, 11), generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.3
    grad = guidance.gradient(z, norm, 2)
    f = lambda zz: float(guidance.cost(norm.denormalize_xi(zz).unflatten(0, (1, 2))).sum())  # noqa: E731
    eps = 1e-6
    for idx in [(0, 0, 5), (1, 1, 4), (0, 1, 7), (1, 0, 10)]:
        dz = torch.zeros_like(z)
        dz[idx] = eps
        assert float(grad[idx]) == pytest.approx((f(z + dz) - f(z - dz)) / (2 * eps), rel=1e-4, abs=1e-8)


def test_guidance_lowers_collision_cost_of_samples():
    """A flow (untrained network, data mean through the obstacles) sampled with and without guidance."""
    torch.manual_seed(0)
    model = FlowModel(TINY).eval()
    model.normalizer.xi_mean.copy_(torch.as_tensor(DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))))
    model.normalizer.xi_std.fill_(0.3)
    inputs = observation_batch([scene()])
    context = model.encode(inputs)
    guidance = CollisionGuidance(GuidanceConfig(scale=300.0, d_safe=0.8), inputs)
    plain = sample(model, context, 32, generator=torch.Generator().manual_seed(1))
    guided = sample(model, context, 32, generator=torch.Generator().manual_seed(1), guidance=guidance)
    before, after = guidance.cost(plain).mean(), guidance.cost(guided).mean()
    assert float(after) < 0.5 * float(before)
    off = sample(model, context, 32, generator=torch.Generator().manual_seed(1), guidance=CollisionGuidance(GuidanceConfig(scale=0.0), inputs))
    torch.testing.assert_close(off, plain)  # lambda = 0 turns guidance off


def test_flow_model_velocity_and_loss_are_finite_without_obstacles():
    torch.manual_seed(0)
    model = FlowModel(TINY)
    batch = observation_batch([Observation.empty(), scene()])
    batch["xi"] = torch.randn(2, 2, 11)
    loss = cfm_loss(model, batch, torch.Generator().manual_seed(0), "ot")
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    out = sample(model, model.encode(batch), 3, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 3, 2, 11) and torch.isfinite(out).all()


def test_errors_name_the_argument():
    model = FlowModel(TINY)
    batch = observation_batch([Observation.empty()])
    batch["xi"] = torch.zeros(1, 2, 11)
    with pytest.raises(ConfigError, match="coupling must be one of"):
        cfm_loss(model, batch, torch.Generator(), "sinkhorn")
    with pytest.raises(ConfigError, match="num_samples"):
        sample(model, model.encode(batch), 0, generator=torch.Generator())
    with pytest.raises(ConfigError, match="steps"):
        sample(model, model.encode(batch), 2, steps=0, generator=torch.Generator())
    with pytest.raises(ConfigError, match="scale"):
        GuidanceConfig(scale=-1.0)
    with pytest.raises(ConfigError, match="unknown fields \\['widht'\\]"):
        FlowModelConfig.from_dict({"unet": {"widht": 3}})


@pytest.mark.parametrize("scenes", ["batched", "single", "single_empty"])
def test_closed_form_guidance_gradient_equals_autograd(scenes):
    """Batched contexts (masked slots at inf) and one context (only its active slots kept)."""
    observations = {"batched": [scene(), Observation.empty()], "single": [scene()],
                    "single_empty": [Observation.empty()]}[scenes]
    inputs = {k: v.double() if v.is_floating_point() else v for k, v in observation_batch(observations).items()}
    B = len(observations)
    guidance = CollisionGuidance(GuidanceConfig(d_safe=0.8), inputs)
    norm = Normalizer().double()
    norm.xi_mean.copy_(torch.as_tensor(DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0))))
    norm.xi_std.fill_(0.3)
    z = torch.randn((B * 5, 2, 11), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    closed, auto = guidance.gradient(z, norm, 5), guidance.gradient_autograd(z, norm, 5)
    torch.testing.assert_close(closed, auto, rtol=1e-9, atol=1e-12)
    if scenes != "single_empty":
        assert closed[:5].abs().sum() > 0  # the scene pushes
    if scenes != "single":
        assert closed[-5:].abs().sum() == 0  # the empty scene pushes nothing
