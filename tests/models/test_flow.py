"""CFM loss, OT coupling and the Euler sampler, against closed forms and plain loops."""

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.flow import Context, FlowModel, FlowModelConfig, cfm_loss, conditional_path, ot_permutation, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.models.normalizer import Normalizer
from crowdfm.observation import Observation

from tiny_configs import TINY_FLOW as TINY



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


def scene() -> Observation:
    obs = Observation.empty(goal=(5.0, 0.0))
    obs.points[:3] = ((2.0, 0.0), (2.0, 0.2), (2.0, -0.2))
    obs.points_mask[:3] = True
    obs.peds[0] = (3.5, 0.5, 0.0, -0.1)
    obs.peds_mask[0] = True
    return obs


def test_sample_subtracts_the_guidance_correction():
    """sample() subtracts guidance(z, normalizer, K) from the velocity at every step: with a constant correction
    g and a zero field, z1 = z0 - g (Euler over [0, 1])."""
    model = FieldModel(lambda z, tau, ctx: torch.zeros_like(z))
    context = Context(torch.zeros(2, 1, 4, dtype=torch.float64), torch.zeros(2, 4, dtype=torch.float64))
    seen = []

    def guidance(z, normalizer, k):
        seen.append((z.shape, k, normalizer is model.normalizer))
        return torch.full_like(z, 0.25)

    out = sample(model, context, 3, steps=4, generator=torch.Generator().manual_seed(2), guidance=guidance)
    z0 = torch.randn((6, 2, 11), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    torch.testing.assert_close(out, (z0 - 0.25).reshape(2, 3, 2, 11))
    assert seen == [((6, 2, 11), 3, True)] * 4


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
    with pytest.raises(ConfigError, match="unknown fields \\['widht'\\]"):
        FlowModelConfig.from_dict({"unet": {"widht": 3}})


