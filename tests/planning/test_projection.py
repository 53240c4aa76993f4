"""The batched PRIEST projection against a plain numpy reference written from DESIGN.md's equations."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.planning.projection import Projection, ProjectionConfig
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import BernsteinBasis

ROBOT = RobotSpec()

BASIS = BernsteinBasis(num_samples=20)  # fewer times keeps the slow reference quick


# ---------------------------------------------------------------------------------------------------------------
# Reference: slow loops over samples, obstacles and times, with DESIGN.md's polar form literally (atan2/cos/sin)
# and one explicit KKT solve per sample and axis with A_o stacked from the *active* obstacles only.


def ref_alpha_d(cfg, basis, c, obstacles, mask, radii):
    """Per sample: obstacle targets (list over active j of (N, 2)), velocity and acceleration targets (N, 2),
    and the residual norms. c (2, n+1) for one sample; obstacles (O, 4); mask (O,); radii (O,)."""
    x, v, acc = basis.P @ c.T, basis.Pdot @ c.T, basis.Pddot @ c.T  # (N, 2)
    targets, r_o = [], []
    for j in range(len(obstacles)):
        if not mask[j]:
            continue
        a = b = radii[j]  # the circle radius: robot radius + body + margin
        tj, rj = np.zeros((len(x), 2)), np.zeros((len(x), 2))
        for k, t in enumerate(basis.times):
            ox, oy = obstacles[j, 0] + obstacles[j, 2] * t, obstacles[j, 1] + obstacles[j, 3] * t
            wc, ws = x[k, 0] - ox, x[k, 1] - oy
            alpha = math.atan2(a * ws, b * wc)
            d = max(1.0, (a * wc * math.cos(alpha) + b * ws * math.sin(alpha))
                    / (a**2 * math.cos(alpha) ** 2 + b**2 * math.sin(alpha) ** 2))
            tj[k] = (ox + a * d * math.cos(alpha), oy + b * d * math.sin(alpha))
            rj[k] = (wc - a * d * math.cos(alpha), ws - b * d * math.sin(alpha))
        targets.append(tj)
        r_o.append(rj)
    tv, ta = np.zeros_like(v), np.zeros_like(acc)
    for k in range(len(v)):
        alpha_v = math.atan2(v[k, 1], v[k, 0])
        d_v = min(ROBOT.v_max, math.hypot(v[k, 0], v[k, 1]))
        tv[k] = (d_v * math.cos(alpha_v), d_v * math.sin(alpha_v))
        alpha_a = math.atan2(acc[k, 1], acc[k, 0])
        d_a = min(ROBOT.a_max, math.hypot(acc[k, 0], acc[k, 1]))
        ta[k] = (d_a * math.cos(alpha_a), d_a * math.sin(alpha_a))
    r_v, r_a = v - tv, acc - ta
    norm = lambda r: math.sqrt(sum(float(np.sum(np.square(e))) for e in r))  # noqa: E731
    residual = norm(r_o) + norm([r_v]) + norm([r_a])
    return targets, tv, ta, (r_o, r_v, r_a), residual


def ref_iteration(cfg, basis, c_bar, state, init, end, obstacles, mask, radii):
    """ONE projection iteration for one sample: c-update by a fresh KKT solve, then alpha/d and lambda."""
    targets, tv, ta, lam = state
    P, Pdot, Pddot = basis.P, basis.Pdot, basis.Pddot
    n, rho = basis.num_coeffs, cfg.rho
    A_o = np.vstack([P] * len(targets)) if targets else np.zeros((0, n))
    rows = [P[0], Pdot[0], Pddot[0]] + ([] if cfg.free_end else [P[-1]])
    A_eq = np.stack(rows)
    Q = np.eye(n) + rho * (A_o.T @ A_o + Pdot.T @ Pdot + Pddot.T @ Pddot)
    kkt = np.block([[Q, A_eq.T], [A_eq, np.zeros((len(rows), len(rows)))]])
    c = np.zeros((2, n))
    for axis in range(2):
        b_o = np.concatenate([t[:, axis] for t in targets]) if targets else np.zeros(0)
        q = -c_bar[axis] - lam[axis] - rho * A_o.T @ b_o - rho * Pddot.T @ ta[:, axis] - rho * Pdot.T @ tv[:, axis]
        b_eq = list(init[:, axis]) + ([] if cfg.free_end else [end[axis]])
        c[axis] = np.linalg.solve(kkt, np.concatenate([-q, b_eq]))[:n]
    targets, tv, ta, (r_o, r_v, r_a), residual = ref_alpha_d(cfg, basis, c, obstacles, mask, radii)
    lam = lam.copy()
    for axis in range(2):
        for r in r_o:
            lam[axis] -= rho * P.T @ r[:, axis]
        lam[axis] -= rho * (Pddot.T @ r_a[:, axis] + Pdot.T @ r_v[:, axis])
    return c, (targets, tv, ta, lam), residual


def ref_project(cfg, basis, c_bar, init, obstacles, mask, radii, end=None):
    """The whole projection for one sample: initialise from c_bar with lambda = 0, then cfg.iterations."""
    targets, tv, ta, _, _ = ref_alpha_d(cfg, basis, c_bar, obstacles, mask, radii)
    state = (targets, tv, ta, np.zeros_like(c_bar))
    for _ in range(cfg.iterations):
        c, state, residual = ref_iteration(cfg, basis, c_bar, state, init, end, obstacles, mask, radii)
    return c, residual


# ---------------------------------------------------------------------------------------------------------------


def random_problem(rng, B, O, basis=BASIS, dtype=torch.float64):
    """Candidates around a straight line, obstacles near the path (some moving, some masked)."""
    line = basis.straight_line([0.0, 0.0], [rng.uniform(0.3, 1.0), rng.uniform(-0.3, 0.3)])
    coeffs = line[None] + rng.normal(0.0, 0.6, size=(B, 2, basis.num_coeffs))
    init = np.stack([np.zeros(2), rng.normal(0, 0.5, 2), rng.normal(0, 0.3, 2)])[None]  # (1, 3, 2)
    xy = rng.uniform([-1.0, -2.0], [5.0, 2.0], size=(O, 2))
    vel = rng.normal(0, 0.5, size=(O, 2)) * (rng.random((O, 1)) < 0.5)
    obstacles = np.concatenate([xy, vel], axis=1)[None]
    mask = rng.random((1, O)) < 0.8
    radii = 0.3 + rng.uniform(0.0, 0.4, size=O)  # the robot's 0.3 m plus a body
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return t(coeffs), t(init), t(obstacles), torch.tensor(mask), t(radii)


@pytest.mark.parametrize("iterations", [1, 3])
@pytest.mark.parametrize("free_end", [True, False])
def test_matches_reference(iterations, free_end):
    rng = np.random.default_rng(iterations + 10 * free_end)
    cfg = ProjectionConfig(iterations=iterations, free_end=free_end, num_static=3, num_dynamic=2)
    coeffs, init, obstacles, mask, radii = random_problem(rng, B=3, O=5)
    end = torch.tensor(rng.uniform([2, -1], [4, 1], size=(3, 2)))
    out, residual, _ = Projection(cfg, BASIS).project(coeffs, init, obstacles, mask, radii, end=end)
    for b in range(3):
        c_ref, r_ref = ref_project(cfg, BASIS, coeffs[b].numpy(), init[0].numpy(), obstacles[0].numpy(),
                                   mask[0].numpy(), radii.numpy(), end[b].numpy())
        np.testing.assert_allclose(out[b].numpy(), c_ref, atol=1e-6)
        assert residual[b].item() == pytest.approx(r_ref, abs=1e-6)


def test_per_sample_obstacles_and_masks_match_reference():
    """Obstacles, masks and radii given per sample (B, O, ...) with different active counts per sample."""
    rng = np.random.default_rng(3)
    cfg = ProjectionConfig(iterations=2, num_static=4, num_dynamic=0)
    B, O = 3, 4
    coeffs, init, _, _, _ = random_problem(rng, B, O)
    obstacles = torch.tensor(np.concatenate([rng.uniform(0, 4, (B, O, 2)), rng.normal(0, 0.3, (B, O, 2))], 2))
    mask = torch.tensor([[True, True, True, True], [True, False, True, False], [False] * 4])
    radii = torch.tensor(0.3 + rng.uniform(0, 0.3, (B, O)))
    out, residual, _ = Projection(cfg, BASIS).project(coeffs, init, obstacles, mask, radii)
    for b in range(B):
        c_ref, r_ref = ref_project(cfg, BASIS, coeffs[b].numpy(), init[0].numpy(), obstacles[b].numpy(),
                                   mask[b].numpy(), radii[b].numpy())
        np.testing.assert_allclose(out[b].numpy(), c_ref, atol=1e-6)
        assert residual[b].item() == pytest.approx(r_ref, abs=1e-6)


@pytest.mark.parametrize("shared_mask", [True, False])
def test_equal_counts_on_different_slots_and_per_sample_obstacles_match_reference(shared_mask):
    """Per-sample obstacles with one mask for the batch (its masked slots are dropped), or per-sample masks with
    the same number of active slots on different slots (one KKT inverse for the batch, masked slots offset)."""
    rng = np.random.default_rng(11)
    cfg = ProjectionConfig(iterations=3, num_static=4, num_dynamic=1)
    B, O = 3, 5
    coeffs, init, _, _, _ = random_problem(rng, B, O)
    obstacles = torch.tensor(np.concatenate([rng.uniform([-1, -2], [5, 2], (B, O, 2)),
                                             rng.normal(0, 0.5, (B, O, 2))], axis=2))
    if shared_mask:
        mask = torch.tensor([[True, False, True, True, False]])
    else:
        mask = torch.tensor([[True, False, True, False, True], [False, True, True, True, False],
                             [True, True, False, False, True]])
    radii = torch.tensor(0.3 + rng.uniform(0, 0.3, (B, O)))
    out, residual, _ = Projection(cfg, BASIS).project(coeffs, init, obstacles, mask, radii)
    for b in range(B):
        c_ref, r_ref = ref_project(cfg, BASIS, coeffs[b].numpy(), init[0].numpy(), obstacles[b].numpy(),
                                   mask[0 if shared_mask else b].numpy(), radii[b].numpy())
        np.testing.assert_allclose(out[b].numpy(), c_ref, atol=1e-6)
        assert residual[b].item() == pytest.approx(r_ref, abs=1e-6)


def test_point_on_obstacle_centre_is_pushed_along_x():
    """atan2(0, 0) = 0: a sample exactly on an obstacle centre gets the same treatment as the reference."""
    cfg = ProjectionConfig(iterations=1, num_static=1, num_dynamic=0)
    coeffs = torch.tensor(BASIS.straight_line([0, 0], [0.5, 0.0]))[None]
    init = torch.zeros(1, 3, 2, dtype=torch.float64)
    init[0, 1, 0] = 0.5
    obstacles = torch.zeros(1, 1, 4, dtype=torch.float64)  # at the robot's start: w = 0 at t = 0
    out, residual, _ = Projection(cfg, BASIS).project(coeffs, init, obstacles, torch.ones(1, 1, dtype=bool),
                                                      torch.full((1,), 0.3, dtype=torch.float64))
    c_ref, r_ref = ref_project(cfg, BASIS, coeffs[0].numpy(), init[0].numpy(), obstacles[0].numpy(),
                               np.ones(1, bool), np.full(1, 0.3))
    np.testing.assert_allclose(out[0].numpy(), c_ref, atol=1e-9)
    assert residual.item() == pytest.approx(r_ref, abs=1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), B=st.integers(1, 3), O=st.integers(0, 4), free_end=st.booleans())
def test_matches_reference_property(seed, B, O, free_end):
    rng = np.random.default_rng(seed)
    cfg = ProjectionConfig(iterations=2, free_end=free_end, num_static=4, num_dynamic=0)
    coeffs, init, obstacles, mask, radii = random_problem(rng, B, O)
    end = torch.tensor(rng.uniform(-3, 3, size=(1, 2)))
    out, residual, _ = Projection(cfg, BASIS).project(coeffs, init, obstacles, mask, radii, end=end)
    for b in range(B):
        c_ref, r_ref = ref_project(cfg, BASIS, coeffs[b].numpy(), init[0].numpy(), obstacles[0].numpy(),
                                   mask[0].numpy(), radii.numpy(), end[0].numpy())
        np.testing.assert_allclose(out[b].numpy(), c_ref, atol=1e-6)
        assert residual[b].item() == pytest.approx(r_ref, abs=1e-6)


# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("free_end", [True, False])
def test_equality_constraints_met(free_end):
    rng = np.random.default_rng(0)
    cfg = ProjectionConfig(free_end=free_end)
    coeffs, _, obstacles, mask, radii = random_problem(rng, B=50, O=30)
    init = torch.tensor(rng.normal(0, 0.5, size=(50, 3, 2)))
    end = torch.tensor(rng.uniform(1, 4, size=(50, 2)))
    out, _, _ = Projection(cfg, BASIS).project(coeffs, init, obstacles, mask, radii, end=end)
    P, Pdot, Pddot = (torch.tensor(m) for m in (BASIS.P, BASIS.Pdot, BASIS.Pddot))
    for row, target in ((P[0], init[:, 0]), (Pdot[0], init[:, 1]), (Pddot[0], init[:, 2])):
        torch.testing.assert_close(out @ row, target, atol=1e-6, rtol=0)
    if not free_end:
        torch.testing.assert_close(out @ P[-1], end, atol=1e-6, rtol=0)


def test_residual_falls_over_iterations():
    """On random crowded scenes the mean residual after 13 iterations is well below that after the first,
    and most samples end lower than they started."""
    rng = np.random.default_rng(1)
    proj = Projection(ProjectionConfig(), BASIS)
    for _ in range(3):
        coeffs, init, obstacles, mask, radii = random_problem(rng, B=64, O=30, dtype=torch.float32)
        _, residual, info = proj.project(coeffs, init, obstacles, mask, radii, track_history=True)
        history = info["history"]  # (iterations, B)
        assert history.shape == (13, 64)
        torch.testing.assert_close(history[-1], residual)
        assert history[-1].mean() < 0.6 * history[0].mean()
        assert (history[-1] < history[0]).float().mean() > 0.9


def test_projection_enforces_bounds_in_open_space():
    """Without obstacles, fast wiggly samples end close to |v| <= v_max, |a| <= a_max."""
    rng = np.random.default_rng(2)
    coeffs, init, _, _, _ = random_problem(rng, B=100, O=0)
    before = np.linalg.norm(BASIS.velocities(coeffs.numpy()), axis=-1).max(axis=1)
    out, residual, info = Projection(ProjectionConfig(iterations=30), BASIS).project(
        coeffs, init, torch.zeros(1, 0, 4), torch.zeros(1, 0, dtype=bool), torch.zeros(0))
    speed = np.linalg.norm(BASIS.velocities(out.numpy()), axis=-1).max(axis=1)
    assert before.mean() > 1.5
    assert np.mean(speed < 1.1) > 0.9
    assert torch.all(info["obstacle"] == 0)


def test_fully_masked_equals_no_obstacles():
    rng = np.random.default_rng(4)
    proj = Projection(ProjectionConfig(), BASIS)
    coeffs, init, obstacles, _, radii = random_problem(rng, B=20, O=30)
    obstacles[0, :5] = float("nan")  # masked slots may hold anything
    none, r_none, _ = proj.project(coeffs, init, torch.zeros(1, 0, 4), torch.zeros(1, 0, dtype=bool), torch.zeros(0))
    masked, r_masked, _ = proj.project(coeffs, init, obstacles, torch.zeros(1, 30, dtype=bool), radii)
    torch.testing.assert_close(masked, none, atol=1e-12, rtol=0)
    torch.testing.assert_close(r_masked, r_none, atol=1e-12, rtol=0)


def test_masked_slot_equals_removed_slot():
    """A masked obstacle right on the path changes nothing: same as leaving the slot out."""
    rng = np.random.default_rng(5)
    proj = Projection(ProjectionConfig(), BASIS)
    coeffs, init, obstacles, _, radii = random_problem(rng, B=10, O=6)
    obstacles[0, 2] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    mask = torch.ones(1, 6, dtype=bool)
    mask[0, 2] = False
    keep = [0, 1, 3, 4, 5]
    a, ra, _ = proj.project(coeffs, init, obstacles, mask, radii)
    b, rb, _ = proj.project(coeffs, init, obstacles[:, keep], mask[:, keep], radii[keep])
    torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    torch.testing.assert_close(ra, rb, atol=1e-12, rtol=0)


def test_obstacle_ahead_is_avoided():
    """A straight line through an obstacle is bent around it: the clearance grows towards a."""
    coeffs = torch.tensor(BASIS.straight_line([0, 0], [0.6, 0.0]), dtype=torch.float32)[None]
    init = torch.tensor([[[0.0, 0.0], [0.6, 0.0], [0.0, 0.0]]])
    obstacles = torch.tensor([[[1.5, 0.05, 0.0, 0.0]]])
    cfg = ProjectionConfig(iterations=50)
    out, residual, info = Projection(cfg, BASIS).project(coeffs, init, obstacles, torch.ones(1, 1, dtype=bool),
                                                         torch.tensor([0.4]))
    before = np.linalg.norm(BASIS.positions(coeffs[0].numpy()) - [1.5, 0.05], axis=1).min()
    after = np.linalg.norm(BASIS.positions(out[0].numpy()) - [1.5, 0.05], axis=1).min()
    assert before < 0.1 and after > 0.3


@pytest.mark.parametrize("B", [1, 1000])
def test_batch_sizes_and_float32(B):
    rng = np.random.default_rng(6)
    coeffs, init, obstacles, mask, radii = random_problem(rng, B=B, O=30, basis=BernsteinBasis(), dtype=torch.float32)
    out, residual, info = Projection().project(coeffs, init, obstacles, mask, radii)
    assert out.shape == (B, 2, 11) and out.dtype == torch.float32
    assert residual.shape == (B,) and torch.isfinite(residual).all()
    ref64, r64, _ = Projection().project(coeffs.double(), init.double(), obstacles.double(), mask, radii.double())
    torch.testing.assert_close(out.double(), ref64, atol=2e-3, rtol=0)


def test_broadcast_init_and_obstacles_equal_per_sample_copies():
    rng = np.random.default_rng(7)
    proj = Projection(ProjectionConfig(), BASIS)
    coeffs, init, obstacles, mask, radii = random_problem(rng, B=4, O=8)
    shared, rs, _ = proj.project(coeffs, init[0], obstacles[0], mask[0], radii)
    copies, rc, _ = proj.project(coeffs, init.expand(4, -1, -1), obstacles.expand(4, -1, -1), mask.expand(4, -1),
                                 radii.expand(4, -1))
    torch.testing.assert_close(shared, copies)
    torch.testing.assert_close(rs, rc)


# ---------------------------------------------------------------------------------------------------------------


def test_bad_input_names_the_argument():
    rng = np.random.default_rng(8)
    proj = Projection(ProjectionConfig(), BASIS)
    coeffs, init, obstacles, mask, radii = random_problem(rng, B=2, O=3)
    bad = coeffs.clone()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(CrowdFMError, match="coeffs"):
        proj.project(bad, init, obstacles, mask, radii)
    bad_init = init.clone()
    bad_init[0, 1, 0] = float("inf")
    with pytest.raises(CrowdFMError, match="init"):
        proj.project(coeffs, bad_init, obstacles, mask, radii)
    bad_obs = obstacles.clone()
    bad_obs[0, 1, 2] = float("nan")
    with pytest.raises(CrowdFMError, match=r"obstacles\[0, 1\]"):
        proj.project(coeffs, init, bad_obs, torch.ones(1, 3, dtype=bool), radii)
    with pytest.raises(CrowdFMError, match="coeffs must have shape"):
        proj.project(coeffs[:, :, :5], init, obstacles, mask, radii)
    with pytest.raises(CrowdFMError, match="max_obstacles"):
        proj.project(coeffs, init, torch.zeros(1, 31, 4, dtype=torch.float64), torch.ones(1, 31, dtype=bool),
                     torch.zeros(31, dtype=torch.float64))
    with pytest.raises(CrowdFMError, match="mask"):
        proj.project(coeffs, init, obstacles, mask.float(), radii)
    with pytest.raises(CrowdFMError, match="end is required"):
        Projection(ProjectionConfig(free_end=False), BASIS).project(coeffs, init, obstacles, mask, radii)


@pytest.mark.parametrize("field,value", [("iterations", 0), ("rho", 0.0), ("rho", float("nan")),
                                         ("num_dynamic", -1), ("num_static", 2.5)])
def test_config_validation(field, value):
    with pytest.raises(ConfigError, match=field):
        ProjectionConfig(**{field: value})
