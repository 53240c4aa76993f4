"""CFM loss, OT coupling and the Euler sampler, against closed forms and plain loops."""

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.flow import (
    SCHEDULES,
    SOLVERS,
    Context,
    FlowModel,
    FlowModelConfig,
    cfm_loss,
    conditional_path,
    evaluations,
    ot_permutation,
    reflow_loss,
    sample,
    time_grid,
)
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


@pytest.mark.parametrize("steps", [1, 3])
def test_reflow_loss_equals_a_plain_euler_loop_then_the_straight_path_loss(steps):
    """Teacher v_T(z, tau) = -0.5 z + tau c (c from the context), student v_S(z) = z; identity normalisers."""
    teacher = FieldModel(lambda z, tau, ctx: -0.5 * z + tau * ctx.reshape(-1, 2, 11))
    student = FieldModel(lambda z, tau, ctx: z)
    ctx = torch.linspace(-2, 2, 44, dtype=torch.float64).reshape(2, 22)
    loss = reflow_loss(student, teacher, {"ctx": ctx}, torch.Generator().manual_seed(7), steps)
    g = torch.Generator().manual_seed(7)  # the documented draw order: xi0, then tau
    xi0 = torch.randn((2, 2, 11), generator=g, dtype=torch.float64)
    tau = torch.rand(2, generator=g, dtype=torch.float64)
    z, c = xi0.clone(), ctx.reshape(2, 2, 11)
    for s in range(steps):  # Euler by hand
        t = s / steps
        z = z + (1 / steps) * (-0.5 * z + t * c)
    t = tau.reshape(2, 1, 1)
    xt = (1 - t) * xi0 + t * z
    want = ((xt - (z - xi0)) ** 2).mean()
    torch.testing.assert_close(loss, want)


def test_reflow_loss_is_zero_for_a_student_that_is_the_teacher_on_straight_paths():
    """A teacher whose field is constant in z (v = c) moves on straight lines: it is its own reflow, loss 0."""
    field = lambda z, tau, ctx: ctx.reshape(-1, 2, 11).expand_as(z)  # noqa: E731
    model = FieldModel(field)
    ctx = torch.linspace(-1, 3, 66, dtype=torch.float64).reshape(3, 22)
    assert float(reflow_loss(model, FieldModel(field), {"ctx": ctx}, torch.Generator().manual_seed(0), 4)) < 1e-20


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




# ---------------------------------------------------------------------------------------------- ODE solvers
def test_time_grids_run_from_noise_to_data():
    for schedule in SCHEDULES:
        for steps in (1, 2, 5, 9):
            grid = time_grid(steps, schedule)
            assert len(grid) == steps + 1 and grid[0] == 0.0 and grid[-1] == 1.0
            assert all(b > a for a, b in itertools.pairwise(grid))
    assert time_grid(5) == [s * (1.0 / 5) for s in range(5)] + [1.0]  # the Euler sampler's own products
    late, early = time_grid(4, "late"), time_grid(4, "early")
    assert late[-1] - late[-2] < late[1] - late[0] and early[1] - early[0] < early[-1] - early[-2]
    with pytest.raises(ConfigError, match="schedule must be one of"):
        time_grid(3, "cosine")
    with pytest.raises(ConfigError, match="steps"):
        time_grid(0)


def _zero_context():
    return Context(torch.zeros(1, 1, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64))


@pytest.mark.parametrize("solver", SOLVERS)
def test_each_solver_calls_the_field_as_often_as_it_says(solver):
    calls = []
    model = FieldModel(lambda z, tau, ctx: calls.append(float(tau)) or torch.zeros_like(z))
    sample(model, _zero_context(), 2, steps=3, generator=torch.Generator().manual_seed(0), solver=solver)
    assert len(calls) == evaluations(solver, 3)
    assert all(0.0 <= t <= 1.0 for t in calls)


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("solver", ["midpoint", "heun"])
def test_second_order_solvers_integrate_a_linear_field_exactly(solver, schedule):
    """dz/dtau = tau: z(1) = z0 + 1/2 for midpoint and Heun on any grid (Euler gives (S-1)/(2S) on the uniform one)."""
    model = FieldModel(lambda z, tau, ctx: torch.ones_like(z) * tau)
    out = sample(model, _zero_context(), 2, steps=3, generator=torch.Generator().manual_seed(0), solver=solver,
                 schedule=schedule)
    z0 = torch.randn((2, 2, 11), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(out[0], z0 + 0.5)


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("solver,order", [("euler", 1), ("midpoint", 2), ("heun", 2), ("ab2", 2)])
def test_solvers_converge_at_their_order(solver, order, schedule):
    """dz/dtau = tau z cos(z) (nonlinear, time-dependent) against a 4000-step Heun reference: doubling the steps
    divides the error by about 2^order."""
    model = FieldModel(lambda z, tau, ctx: tau * z * torch.cos(z))

    def run(steps, s=solver, g=schedule):
        return sample(model, _zero_context(), 4, steps=steps, generator=torch.Generator().manual_seed(3), solver=s,
                      schedule=g)

    exact = run(4000, "heun", "uniform")
    errors = [float((run(steps) - exact).abs().max()) for steps in (16, 32, 64)]
    for coarse, fine in itertools.pairwise(errors):
        assert 2 ** order * 0.7 < coarse / fine < 2 ** order * 1.4, errors


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_solver_subtracts_the_guidance_at_every_evaluation(solver):
    """A zero field and a constant correction g: every solver gives z1 = z0 - g, and the guidance sees z at every
    network evaluation."""
    model = FieldModel(lambda z, tau, ctx: torch.zeros_like(z))
    seen = []

    def guidance(z, normalizer, k):
        seen.append(z.shape)
        return torch.full_like(z, 0.25)

    out = sample(model, _zero_context(), 3, steps=4, generator=torch.Generator().manual_seed(2), guidance=guidance,
                 solver=solver, schedule="late")
    z0 = torch.randn((3, 2, 11), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    torch.testing.assert_close(out[0], z0 - 0.25)
    assert len(seen) == evaluations(solver, 4)


def test_a_bad_solver_is_named():
    model = FieldModel(lambda z, tau, ctx: torch.zeros_like(z))
    with pytest.raises(ConfigError, match="solver must be one of"):
        sample(model, _zero_context(), 1, generator=torch.Generator(), solver="rk45")


@pytest.mark.parametrize("steps", [1, 2, 5])
def test_endpoint_guidance_equals_a_plain_euler_loop(steps):
    """guide_at="endpoint": every Euler step evaluates the guidance at z + (1 - tau) v(z, tau) (the field's
    predicted sample) and subtracts it from v; against a plain loop with a nonlinear field and guidance."""
    field = lambda z, tau, ctx: torch.sin(z) * (1.0 + tau) + ctx[:, :1, None].repeat_interleave(2, 0)  # noqa: E731
    model = FieldModel(field)
    ctx = torch.tensor([[0.3, 0.0], [-0.2, 0.0]], dtype=torch.float64)
    context = Context(ctx[:, None], ctx)
    guidance = lambda y, normalizer, k: 0.4 * y**3 - 0.1  # noqa: E731
    out = sample(model, context, 2, steps=steps, generator=torch.Generator().manual_seed(4), guidance=guidance,
                 guide_at="endpoint")
    z = torch.randn((4, 2, 11), generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    for s in range(steps):
        tau = s / steps
        v = field(z, torch.as_tensor(tau, dtype=z.dtype), ctx)
        z = z + (v - guidance(z + (1 - tau) * v, None, 2)) / steps
    torch.testing.assert_close(out, z.reshape(2, 2, 2, 11))
    current = sample(model, context, 2, steps=steps, generator=torch.Generator().manual_seed(4), guidance=guidance)
    assert not torch.allclose(current, out)  # the default evaluates at z itself


def test_endpoint_guidance_without_guidance_is_the_plain_flow():
    model = FieldModel(lambda z, tau, ctx: torch.cos(z) - tau)
    a = sample(model, _zero_context(), 3, steps=3, generator=torch.Generator().manual_seed(1), guide_at="endpoint")
    b = sample(model, _zero_context(), 3, steps=3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)


def test_a_bad_guidance_place_is_named():
    model = FieldModel(lambda z, tau, ctx: torch.zeros_like(z))
    with pytest.raises(ConfigError, match="guide_at must be one of"):
        sample(model, _zero_context(), 1, generator=torch.Generator(), guide_at="start")
    from crowdfm.planning.guidance import GuidanceConfig

    with pytest.raises(ConfigError, match="GuidanceConfig.at must be"):
        GuidanceConfig(at="start")
