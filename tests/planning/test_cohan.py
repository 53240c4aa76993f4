"""Planner "cohan" (CoHAN 2.0's human-aware TEB): every edge's residual and Jacobian against finite differences,
the assembled sparse problem, band resizing, the band on an empty corridor, a head-on human in closed loop, the
mode machine on scripted situations, odd observations and the config's checks."""

import numpy as np
import pytest
from references import grid_dijkstra
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning.base import available_planners, make_planner
from crowdfm.planning.baselines import teb_edges as te
from crowdfm.planning.baselines.cohan import (
    Band, CoHANConfig, CoHANPlanner, Mode, ModeMachine, Scene, TEBOptimizer, auto_resize, band_from_path, polyline,
    straight_band, via_points_along,
)
from crowdfm.planning.controller import Controller
from crowdfm.sim.global_path import GlobalPlanner, GlobalPlannerConfig
from crowdfm.sim.robot import Robot
from crowdfm.trajectory import DEFAULT_BASIS

EPS = 0.01


def make_obs(points=(), peds=(), subgoal=(3.0, 0.0), v=0.0) -> Observation:
    obs = Observation.empty(goal=subgoal, velocity=(v, 0.0))
    points, peds = np.asarray(points, np.float32).reshape(-1, 2), np.asarray(peds, np.float32).reshape(-1, 4)
    obs.points[: len(points)], obs.points_mask[: len(points)] = points, True
    obs.peds[: len(peds)], obs.peds_mask[: len(peds)] = peds, True
    return obs


# --- edges against finite differences ---------------------------------------------------------------------------


def _segment(rng, E, step=0.15):
    """(E, 6) consecutive poses a short random step apart (headings near the step's direction or not)."""
    p1 = rng.uniform(-3, 3, (E, 2))
    p2 = p1 + rng.normal(0, step, (E, 2))
    return np.concatenate([p1, rng.uniform(-np.pi, np.pi, (E, 1)), p2, rng.uniform(-np.pi, np.pi, (E, 1))], 1)


def _values(name, rng, E):
    """Random gathered values (E, K) and constants for the edge `name`."""
    dt = lambda: rng.uniform(0.05, 0.3, (E, 1))  # noqa: E731
    if name == "segment":
        return np.concatenate([_segment(rng, E), dt()], 1), dict(v_max=0.7, v_back=0.4, w_max=rng.choice([1.2, 1.1], E),
                                                                 nominal=rng.uniform(0, 1, E), eps=EPS)
    if name == "acceleration":
        a, b = _segment(rng, E), _segment(rng, E)
        b[:, :3] = a[:, 3:]
        return np.concatenate([a, b[:, 3:], dt(), dt()], 1), dict(acc_max=0.3, alpha_max=0.4, eps=EPS)
    if name == "acceleration_start":
        return np.concatenate([_segment(rng, E), dt()], 1), dict(v0=0.4, w0=-0.2, acc_max=0.3, alpha_max=0.4, eps=EPS)
    if name == "via_point":
        return _segment(rng, E)[:, :3], dict(points=rng.uniform(-3, 3, (E, 2)))
    if name == "obstacle":
        v = _segment(rng, E)[:, :3]
        return v, dict(points=v[:, :2] + rng.normal(0, 0.5, (E, 2)), radius=0.34, min_dist=0.2, eps=EPS)
    if name == "safety":
        v = _segment(rng, E, step=0.8)
        return v, dict(radius=0.64, min_dist=0.6, eps=EPS)
    if name == "relative_velocity":
        r, h = _segment(rng, E), _segment(rng, E)
        h[:, :2] = r[:, :2] + rng.normal(0, 1.0, (E, 2))
        h[:, 3:5] = h[:, :2] + rng.normal(0, 0.15, (E, 2))
        return np.concatenate([r, dt(), h, dt()], 1), dict(threshold=1.5, eps=EPS)
    if name == "visibility":
        v = _segment(rng, E, step=0.7)
        v[:, 5] = v[:, 2] + rng.uniform(-1.4, 1.4, E)  # headings mostly agree
        return v, dict(fov=np.pi / 2, threshold=2.5, eps=EPS)
    raise KeyError(name)


EDGES = {"segment": te.edge_segment, "acceleration": te.edge_acceleration, "acceleration_start": te.edge_acceleration_start,
         "via_point": te.edge_via_point, "obstacle": te.edge_obstacle, "safety": te.edge_safety,
         "relative_velocity": te.edge_relative_velocity, "visibility": te.edge_visibility}


@pytest.mark.parametrize("name", sorted(EDGES))
@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_edge_jacobian_matches_finite_differences(name, seed):
    """Central differences of each residual against the analytic Jacobian, wherever the edge is smooth around
    the point (a penalty switching on or off between x - h and x + h is a kink: those entries are skipped, and
    at least half of them must be checkable)."""
    rng = np.random.default_rng(seed)
    v, kw = _values(name, rng, 16)
    fn, h = EDGES[name], 1e-6
    e, J = fn(v, **kw)
    assert e.shape == J.shape[:2] and J.shape == (16, e.shape[1], v.shape[1]) and np.all(np.isfinite(J))
    checked = total = 0
    for k in range(v.shape[1]):
        vp, vm = v.copy(), v.copy()
        vp[:, k] += h
        vm[:, k] -= h
        (ep, Jp), (em, Jm) = fn(vp, **kw), fn(vm, **kw)
        fd = (ep - em) / (2 * h)  # (E, R)
        smooth = np.abs(Jp[:, :, k] - Jm[:, :, k]) <= 1e-3 * (1 + np.abs(J[:, :, k]))
        np.testing.assert_allclose(J[:, :, k][smooth], fd[smooth], rtol=1e-4, atol=1e-5)
        checked, total = checked + smooth.sum(), total + smooth.size
    assert checked >= total / 2


@pytest.mark.parametrize("name", sorted(EDGES))
@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_compiled_kernels_match_the_edge_functions(name, seed):
    """Each compiled kernel (`teb_kernels`, backend "numba") against its numpy edge function (the reference,
    checked against finite differences above): the weighted residuals and Jacobian blocks of a one-term problem,
    the edges reading z through a shuffled index, per-edge weights."""
    rng = np.random.default_rng(seed)
    v, kw = _values(name, rng, 16)
    kw = {k: (np.ascontiguousarray(a) if isinstance(a, np.ndarray) else a) for k, a in kw.items()}
    E, K = v.shape
    perm = rng.permutation(E * K)
    z = np.empty(E * K)
    z[perm] = v.ravel()
    index = perm.reshape(E, K)
    R = EDGES[name](v, **kw)[0].shape[1]
    weights = rng.uniform(0.1, 10.0, (E, R))
    out = []
    for backend in ("numba", "numpy"):
        prob = te.Problem(z, np.ones(E * K, bool), [te.Term(name, EDGES[name], index, weights, kw)], backend=backend)
        out.append(prob.evaluate(z))
    (r1, (J1,)), (r2, (J2,)) = out
    np.testing.assert_allclose(r1, r2, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(J1, J2, rtol=1e-13, atol=1e-13)


def test_backends_agree_on_the_joint_problem_and_its_optimum():
    """The dual-band problem's normal equations from the compiled kernels against the numpy reference's, and the
    whole optimisation (4 x 8 LM iterations with resizing) from the same scene: the same bands to rounding."""
    rng = np.random.default_rng(11)
    probs = [_dual_problem(np.random.default_rng(2), backend=b) for b in ("numba", "numpy")]
    x = probs[0].z[probs[0].free] + rng.normal(0, 1e-2, probs[0].num_free)
    (ab1, g1), (ab2, g2) = [p.normal_equations(*p.evaluate(x)) for p in probs]
    np.testing.assert_allclose(ab1, ab2, rtol=1e-12, atol=1e-12 * np.abs(ab2).max())
    np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-12 * np.abs(g2).max())
    obs = make_obs(points=corridor()[::3], peds=[[3.0, 0.3, -0.8, 0.0], [4.0, -1.0, -0.5, 0.3]], v=0.5)
    plans = [CoHANPlanner(CoHANConfig(backend=b)).plan(obs) for b in ("numba", "numpy")]
    assert plans[0].info["mode"] == "dual" and len(plans[0].info["human_bands"]) == 2
    for key in ("band", "band_dts"):
        np.testing.assert_allclose(plans[0].info[key], plans[1].info[key], rtol=0, atol=1e-9)
    for a, b in zip(plans[0].info["human_bands"], plans[1].info["human_bands"]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    np.testing.assert_allclose(plans[0].command, plans[1].command, rtol=0, atol=1e-9)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_normal_equation_kernel_skips_zero_rows_without_changing_a_bit(seed):
    """`teb_kernels.accumulate_normal` (which skips all-zero Jacobian rows and edges) against the plain loop over
    every component, bit for bit: Jacobians with zero rows and edges, and a non-finite residual."""
    from crowdfm.planning.baselines import teb_kernels as tk
    rng = np.random.default_rng(seed)
    E, R, K, n = 12, 3, 5, 20
    J = rng.normal(size=(E, R, K)) * (rng.random((E, R, 1)) < 0.5)  # rows zeroed at random
    J[rng.random(E) < 0.3] = 0.0  # whole edges zero
    r = rng.normal(size=E * R)
    r[rng.integers(E * R)] = np.inf if rng.random() < 0.5 else 0.0
    pk, pl = (a.astype(np.int64) for a in np.triu_indices(K))
    hpos = rng.integers(0, 30, (E, len(pk)))
    gpos = rng.integers(0, n, (E, K))
    ab, g = np.zeros(31), np.zeros(n + 1)
    tk.accumulate_normal(J, r, hpos, gpos, pk, pl, ab, g)
    ab_ref, g_ref = np.zeros(31), np.zeros(n + 1)
    with np.errstate(invalid="ignore"):
        for e in range(E):
            for p, (k, l) in enumerate(zip(pk, pl)):
                s = 0.0
                for c in range(R):
                    s += J[e, c, k] * J[e, c, l]
                ab_ref[hpos[e, p]] += s
            for k in range(K):
                s = 0.0
                for c in range(R):
                    s += r[e * R + c] * J[e, c, k]
                g_ref[gpos[e, k]] += s
    np.testing.assert_array_equal(ab, ab_ref)
    np.testing.assert_array_equal(g, g_ref)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_segment_components_are_tebs_edges(seed):
    """Each component of the fused segment edge against TEB's formula written out plainly, one segment at a time:
    EdgeVelocity (speed |ds| / dT * sign of ds along th1, smoothed; turn rate), the nominal speed, EdgeTimeOptimal,
    EdgeShortestPath, EdgeKinematicsDiffDrive."""
    rng = np.random.default_rng(seed)
    v, kw = _values("segment", rng, 8)
    e, _ = te.edge_segment(v, **kw)
    for j, (x1, y1, th1, x2, y2, th2, dT) in enumerate(v):
        dx, dy = x2 - x1, y2 - y1
        z = 100.0 * (dx * np.cos(th1) + dy * np.sin(th1))
        speed = np.hypot(dx, dy) / dT * z / (1.0 + abs(z))
        omega = float(te.wrap(np.array([th2 - th1]))[0]) / dT
        w_max = kw["w_max"][j]

        def interval(x, lo, hi):
            return max(lo + EPS - x, 0.0) + max(x - (hi - EPS), 0.0)

        expected = [interval(speed, -0.4, 0.7), interval(omega, -w_max, w_max), speed - kw["nominal"][j], dT,
                    np.hypot(dx, dy), (np.cos(th1) + np.cos(th2)) * dy - (np.sin(th1) + np.sin(th2)) * dx,
                    max(0.0, -(dx * np.cos(th1) + dy * np.sin(th1)))]
        np.testing.assert_allclose(e[j], expected, rtol=1e-12, atol=1e-12)
    assert e.shape[1] == len(te.SEGMENT_COMPONENTS)


def test_penalties_match_teb():
    x = np.array([-1.0, -0.5, 0.0, 0.5, 0.695, 1.0])
    val, _ = te.bound_to_interval(x, -0.4, 0.7, 0.01)
    np.testing.assert_allclose(val, [0.61, 0.11, 0.0, 0.0, 0.005, 0.31])
    val, d = te.bound_from_below_quad(np.array([0.0, 0.5, 0.7]), 0.6, 0.01)
    np.testing.assert_allclose(val, [0.61**2 + 0.61, 0.11**2 + 0.11, 0.0])
    np.testing.assert_allclose(d, [-2.22, -1.22, 0.0])
    val, _ = te.bound_from_above(np.array([1.0, 2.0]), 1.5, 0.01)
    np.testing.assert_allclose(val, [0.0, 0.51])


def _dual_problem(rng, backend="numba"):
    cfg = CoHANConfig(backend=backend)
    robot = straight_band([0, 0, 0], [3, 0.3, 0.1], 0.0875, 0.7, 1.2)
    humans = [straight_band([4, 1, np.pi], [-0.5, 0, np.pi], 0.16, 1.3, 1.1),
              straight_band([1.5, -0.8, 2.0], [-0.5, 0, 2.5], 0.16, 1.3, 1.1)]
    bands = [auto_resize(b, cfg.dt_ref, cfg.dt_hysteresis, 3, 100) for b in [robot] + humans]
    for b in bands:  # jitter the inner poses so that edges are active
        b.poses[1:-1] += rng.normal(0, 0.05, b.poses[1:-1].shape)
    scene = Scene(points=rng.uniform(-1, 4, (40, 2)), agents=np.array([[4, 1, -1, 0], [1.5, -0.8, -0.5, 0.5]]),
                  agent_goals=np.array([[-0.5, 0], [-0.5, 0]]), dynamic=np.array([[2.0, 1.5, 0.0, -0.8]]), v0=0.3)
    return TEBOptimizer(cfg).problem(bands, scene)


def test_problem_jacobian_matches_finite_differences_and_cost_is_teb_cost():
    prob = _dual_problem(np.random.default_rng(3))
    names = {t.name for t in prob.terms}
    assert {"segment", "acceleration", "acceleration_start", "via_point", "obstacle", "safety", "relative_velocity",
            "visibility"} <= names
    assert set(te.SEGMENT_COMPONENTS) <= set(prob.costs(prob.z[prob.free]))  # TEB's edges reported one by one
    x = prob.z[prob.free]
    J = prob.jacobian(x).toarray()
    assert J.shape == (prob.num_residuals, len(x)) and prob.sparsity.nnz < 0.1 * J.size  # sparse
    h, checked = 1e-6, 0
    for k in np.random.default_rng(0).choice(len(x), 60, replace=False):
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        fd = (prob.residuals(xp) - prob.residuals(xm)) / (2 * h)
        Jp, Jm = prob.jacobian(xp).toarray()[:, k], prob.jacobian(xm).toarray()[:, k]
        smooth = np.abs(Jp - Jm) <= 1e-3 * (1 + np.abs(J[:, k]))
        np.testing.assert_allclose(J[smooth, k], fd[smooth], rtol=1e-4, atol=1e-5)
        checked += smooth.mean()
    assert checked > 0.9 * 60
    # sum of squared residuals = sum over edges of w e^2 (TEB's cost)
    r = prob.residuals(x)
    z = prob.state(x)
    teb = sum(float((t.weights * t.fn(z[t.index], **t.kwargs)[0] ** 2).sum()) for t in prob.terms)
    assert float(r @ r) == pytest.approx(teb, rel=1e-12)
    assert sum(prob.costs(x).values()) == pytest.approx(teb, rel=1e-12)


def test_banded_normal_equations_match_the_dense_ones():
    """J^T r, and solves of (J^T J + lambda I) from the banded storage, against the dense Jacobian's; the band
    interleaving keeps the bandwidth a small multiple of the 12 entries (3 bands x (pose + dT)) per index."""
    prob = _dual_problem(np.random.default_rng(5))
    x = prob.z[prob.free] + np.random.default_rng(6).normal(0, 1e-3, prob.num_free)
    r, blocks = prob.evaluate(x)
    ab, g = prob.normal_equations(r, blocks)
    J = prob.jacobian(x).toarray()
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-10)
    H = J.T @ J
    assert prob.bandwidth <= 3 * 12 < prob.num_free / 4
    b = np.random.default_rng(7).normal(size=prob.num_free)
    for lam in (1e-3, 1.0):
        damped = ab.copy()
        damped[-1] += lam
        np.testing.assert_allclose(prob.solve(damped, b), np.linalg.solve(H + lam * np.eye(len(b)), b), rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="twice"):
        te.Problem(np.zeros(6), np.ones(6, bool), [te.Term("dup", te.edge_safety, np.array([[0, 1, 2, 0, 4, 5]]), [1.0],
                                                            dict(radius=0.6, min_dist=0.6, eps=EPS))])


def _dt_slots(prob):
    """Indices into z of the time steps: what the segment edges read last."""
    return next(t.index[:, -1] for t in prob.terms if t.name == "segment")


def test_levenberg_marquardt_lowers_the_cost_and_matches_trf():
    prob = _dual_problem(np.random.default_rng(4))
    x0 = prob.z[prob.free]
    lower = np.where(np.isin(np.flatnonzero(prob.free), _dt_slots(prob)), 0.01, -np.inf)
    x, stats = te.levenberg_marquardt(prob, x0, lower, 30)
    r0 = prob.residuals(x0)
    assert stats["cost"] < 0.2 * float(r0 @ r0) and np.all(x >= lower) and stats["iterations"] > 5
    from scipy.optimize import least_squares
    trf = least_squares(prob.residuals, np.maximum(x0, lower + 1e-9), jac=prob.jacobian, bounds=(lower, np.inf), method="trf", max_nfev=30)
    assert 0.33 < stats["cost"] / (2 * trf.cost) < 3.0  # the two solvers reach costs of one order


# --- bands --------------------------------------------------------------------------------------------------------


def test_auto_resize_keeps_ends_and_time_and_brings_steps_to_dt_ref():
    band = straight_band([0, 0, 0], [3, 1, 0.3], 0.5, 0.7, 1.2)  # coarse: steps of ~0.75 s
    out = auto_resize(band, 0.125, 0.0125, 3, 100)
    np.testing.assert_allclose(out.poses[[0, -1]], band.poses[[0, -1]])
    assert out.dts.sum() == pytest.approx(band.dts.sum())
    assert np.all(np.abs(out.dts[:-1] - 0.125) <= 0.0125 + 1e-9) and out.dts[-1] <= 0.25
    fine = straight_band([0, 0, 0], [3, 0, 0], 0.02, 0.7, 1.2, max_samples=500)  # steps of ~0.03 s: merged
    out = auto_resize(fine, 0.125, 0.0125, 3, 100)
    assert len(out.poses) < len(fine.poses) / 3 and out.dts.sum() == pytest.approx(fine.dts.sum())


def corridor(length=8.0, half_width=1.5):
    xs = np.arange(-1.0, length, 0.16)
    return np.concatenate([np.stack([xs, np.full_like(xs, s * half_width)], 1) for s in (-1, 1)])


def test_empty_corridor_band_is_straight_and_time_optimal_at_the_speed_limit():
    pts = corridor()
    pts = pts[np.argsort(np.hypot(*pts.T))][:100]
    planner = make_planner("cohan")
    plan = planner.plan(make_obs(points=pts, subgoal=(3.0, 0.0), v=0.7))
    band, dts = plan.info["band"], plan.info["band_dts"]
    assert plan.info["mode"] == "single" and plan.safe
    assert np.abs(band[:, 1]).max() < 1e-3 and np.abs(band[:, 2]).max() < 1e-3  # straight, heading along it
    seg = np.concatenate([band[:-1], band[1:], dts[:, None]], 1)
    speed, _ = te.signed_speed(seg)  # TEB's own speed measure, the one its velocity edge bounds
    assert np.all(np.abs(speed - (0.7 - EPS)) < 0.015), speed
    assert np.all(np.abs(dts - 0.125) <= 0.0125 + 1e-9)  # resized to dt_ref
    assert plan.command[0] == pytest.approx(0.7) and abs(plan.command[1]) < 1e-6  # at the limit, straight
    # the plan's trajectory is the band in time, held at its end
    np.testing.assert_allclose(plan.waypoints[-1], [3.0, 0.0], atol=0.05)
    np.testing.assert_allclose(plan.waypoints, DEFAULT_BASIS.positions(plan.coeffs))


def test_band_bends_around_an_obstacle_on_the_straight_line():
    ring = np.array([1.5, 0.2]) + 0.2 * np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], 1)
    plan = make_planner("cohan").plan(make_obs(points=ring, subgoal=(3.0, 0.0), v=0.5))
    band = plan.info["band"]
    clearance = np.hypot(*(band[:, None, :2] - ring[None]).transpose(2, 0, 1)).min()
    assert clearance > 0.34 + 0.1, clearance  # off the line, beyond the footprint
    assert band[:, 1].min() < -0.3  # around the side away from the obstacle's centre
    # (within ~0.1 m of dead on the line, 32 iterations from the straight initial band do not get it round:
    # TEB's local minimum, which its homotopy planning, not enabled in CoHAN's configuration, exists for)


# --- closed loop --------------------------------------------------------------------------------------------------


def drive(peds_world, goal=(6.0, 0.0), steps=80, v0=0.7):
    """The planner through the controller on a Robot among constant-velocity pedestrians (like
    tests/planning/test_baselines.drive). Returns (distance to goal, min centre distance, lateral offsets (T,))."""
    planner, controller, robot = make_planner("cohan"), Controller(), Robot()
    robot.v = v0
    goal, peds = np.asarray(goal, float), np.asarray(peds_world, float).reshape(-1, 4).copy()
    min_ped, lateral = np.inf, []
    for _ in range(steps):
        c, s = np.cos(robot.pose[2]), np.sin(robot.pose[2])
        rot = np.array([[c, -s], [s, c]])
        rel_goal = (goal - robot.position) @ rot
        dist = np.linalg.norm(rel_goal)
        if dist < 0.3:
            break
        ego = np.concatenate([(peds[:, :2] - robot.position) @ rot, peds[:, 2:] @ rot], 1)
        obs = make_obs((), ego, subgoal=rel_goal * min(1.0, 3.0 / dist), v=robot.v)
        robot.step(*controller.command(planner.plan(obs)), 0.1)
        peds[:, :2] += 0.1 * peds[:, 2:]
        min_ped = min(min_ped, np.linalg.norm(peds[:, :2] - robot.position, axis=1).min())
        lateral.append(robot.position[1] - peds[0, 1])
    return float(np.linalg.norm(goal - robot.position)), float(min_ped), np.array(lateral)


def test_head_on_human_bands_pass_on_opposite_sides():
    """One cycle, a human 3 m ahead walking at the robot: the joint optimum has the robot's band on one side
    and the human's on the other (CoHAN's cooperative plan), the bands apart at every common index."""
    plan = make_planner("cohan").plan(make_obs(peds=[[3.0, 0.05, -0.8, 0.0]], subgoal=(3.0, 0.0), v=0.7))
    band, human = plan.info["band"], plan.info["human_bands"][0]
    assert plan.info["mode"] == "dual"
    assert band[:, 1].min() < -0.15 and band[:, 1].max() < 0.01  # the robot right
    assert human[:, 1].max() > 0.15 and human[:, 1].min() > -0.01  # the human left
    assert plan.command[1] < 0  # turning right now


@pytest.mark.slow
def test_closed_loop_head_on_constant_velocity_human_kept_at_0_6_m():
    """A head-on walker who never yields, 4 x 8 LM iterations a cycle (the lab's). The global plan stays straight
    (a moving human is in neither agent layer); what keeps the distance is TEB's initialisation along it, a pose
    every 0.4 m (teb_init_skip_dist) split by the resizing: bands initialised a pose every dt_ref * max_vel_x
    (`initial_path="straight"`) come to 0.56 m, under-converged (0.66 m with 16 iterations, 0.82 m with 32)."""
    to_goal, to_ped, lateral = drive([[6.0, 0.05, -0.8, 0.0]], steps=50)
    assert to_ped >= 0.6, to_ped
    assert to_goal < 5.0 and np.abs(lateral).max() > 0.3  # it made progress, passing on one side


# --- the global plan and the bands along it ----------------------------------------------------------------------


def test_band_from_path_is_tebs_init_trajectory_to_goal():
    """TEB's initTrajectoryToGoal(plan) with teb_init_skip_dist: a pose at the first plan point >= skip from the last
    one taken, headings along the plan's next segment, each time step max(distance / v, turn / w); poses midway
    to the goal while fewer than min_samples."""
    path = np.array([[0.0, 0.0], [0.13, 0.0], [0.26, 0.0], [0.39, 0.0], [0.52, 0.0], [0.52, 0.13], [0.52, 0.26],
                     [0.52, 0.39], [0.52, 0.52], [0.52, 0.60]])
    band = band_from_path(path, 0.3, 1.5, v_max=0.7, w_max=1.2, min_samples=3, skip=0.4)
    # taken: index 4 (0.52 from the start), 8 (0.52 from index 4); then the goal
    np.testing.assert_allclose(band.poses, [[0, 0, 0.3], [0.52, 0, np.pi / 2], [0.52, 0.52, np.pi / 2],
                                            [0.52, 0.60, 1.5]], atol=1e-12)
    np.testing.assert_allclose(band.dts, [max(0.52 / 0.7, (np.pi / 2 - 0.3) / 1.2), 0.52 / 0.7,
                                          max(0.08 / 0.7, (np.pi / 2 - 1.5) / 1.2)], rtol=1e-12)
    short = band_from_path(np.array([[0.0, 0.0], [0.1, 0.0]]), 0.0, 0.4, 0.7, 1.2, min_samples=4, skip=0.4)
    np.testing.assert_allclose(short.poses, [[0, 0, 0], [0.05, 0, 0.2], [0.075, 0, 0.3], [0.1, 0, 0.4]], atol=1e-12)
    every = band_from_path(path, 0.0, 0.0, 0.7, 1.2, skip=0.0)  # no skipping: every plan point
    np.testing.assert_allclose(every.poses[:, :2], path)
    # via-points: each plan point >= 0.2 m from the last one taken (TEB's updateViaPointsContainer)
    np.testing.assert_allclose(via_points_along(path, 0.2), path[[2, 4, 6, 8]])


def _brute_force_path_cost(points, still, subgoal, cfg):
    """The path costmap written plainly (cell by cell: occupied cells hold a point, in the grid or beyond it, a
    cell is lethal within
    inscribed_radius of an occupied cell's centre or within stopped_agent_radius of a still human, inflated cells
    cost 1 + inflated_cost x (1 - (d - inscribed) / (inflation - inscribed)) per metre) and a heapq Dijkstra
    over it, 8-connected without corner cutting, edge = length x mean cell cost, between the cells of the robot
    and the subgoal (inf: none)."""
    res, m = cfg.costmap_resolution, cfg.costmap_margin
    lo = np.minimum(0.0, subgoal) - m
    nx, ny = (int(v) for v in np.ceil((np.maximum(0.0, subgoal) + m - lo) / res))
    occupied = {tuple(int(v) for v in np.floor((p - lo) / res)) for p in points}  # in the grid or beyond it
    free, cost = np.ones((nx, ny), bool), np.ones((nx, ny))
    for ix in range(nx):
        for iy in range(ny):
            centre = lo + (np.array([ix, iy]) + 0.5) * res
            d = min((np.hypot(ix - a, iy - b) * res for a, b in occupied), default=np.inf)
            if d <= cfg.inscribed_radius or any(np.hypot(*(centre - h)) <= cfg.stopped_agent_radius for h in still):
                free[ix, iy] = False
            span = cfg.inflation_radius - cfg.inscribed_radius
            cost[ix, iy] = 1.0 + cfg.inflated_cost * min(max(1.0 - (d - cfg.inscribed_radius) / span, 0.0), 1.0)
    start, goal = (tuple(int(v) for v in np.floor((q - lo) / res)) for q in (np.zeros(2), subgoal))
    if not (free[start] and free[goal]):
        return None  # the planner snaps such ends to the nearest free cell: not compared
    return grid_dijkstra(free, cost, res, start, goal)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=25, deadline=None)
def test_path_costmap_and_its_search_match_a_brute_force_reference(seed):
    """Small grids (a 1.6 m subgoal, 0.5 m margin, 0.1 m cells) with a random wall of LiDAR points across the way
    (often with a gap) and a still human: the least path cost on `path_costmap` (GlobalPlanner's Dijkstra) is the
    brute-force one, and `global_plan` returns a path from the robot to the subgoal that enters no lethal cell
    (the straight segment where the subgoal is walled off)."""
    rng = np.random.default_rng(seed)
    cfg = CoHANConfig(costmap_margin=0.5)
    planner = CoHANPlanner(cfg)
    subgoal = np.array([1.6, rng.uniform(-0.4, 0.4)])
    ys = np.arange(-0.6, 0.61, 0.05) + rng.uniform(0.01, 0.04)  # off the cell boundaries (a tie could go either way)
    gap = rng.uniform(-0.6, 0.6)
    wall = np.stack([np.full_like(ys, rng.uniform(0.6, 1.0)), ys], 1)
    wall = wall[np.abs(ys - gap) > rng.uniform(0.0, 0.7)]  # (P, 2)
    still = rng.uniform([0.3, -0.5], [1.4, 0.5], (int(rng.integers(0, 2)), 2))
    obs = make_obs(points=wall, peds=[[*h, 0.0, 0.0] for h in still], subgoal=subgoal).sanitized()
    points, marked = planner.costmap_obstacles(obs)  # the wall less the human's returns, the human
    assert len(marked) == len(still) and len(points) == (np.hypot(*(wall[:, None] - still[None]).transpose(2, 0, 1))
                                                          > cfg.agent_radius + 0.1 + 1e-6).all(1).sum()
    grid = planner.path_costmap(points, marked, subgoal)
    search = GlobalPlanner(grid, GlobalPlannerConfig(margin=cfg.inflation_radius - cfg.inscribed_radius,
                                                     margin_cost=cfg.inflated_cost))
    reference = _brute_force_path_cost(points, marked, subgoal, cfg)
    if reference is not None:
        assert search.cost(np.zeros(2), subgoal) == pytest.approx(reference, rel=1e-9, abs=1e-12)
    path = planner.global_plan(obs, subgoal)
    np.testing.assert_allclose(path[[0, -1]], [[0.0, 0.0], subgoal], atol=1e-6)
    if reference is not None and np.isfinite(reference):
        dense = np.concatenate([np.linspace(a, b, 10) for a, b in zip(path[:-1], path[1:])])
        # clear of the lethal radii to within a cell (cell-centre distances; GlobalPlanner pulls the string between
        # cell centres, then puts the real ends in)
        res = cfg.costmap_resolution
        for obstacles, radius in ((points, cfg.inscribed_radius), (marked, cfg.stopped_agent_radius)):
            if len(obstacles):
                assert np.hypot(*(dense[:, None] - obstacles[None]).transpose(2, 0, 1)).min() > radius - res
        # string-pulled, so no longer than the grid path (whose ends are the cell centres: up to half a diagonal off)
        assert np.hypot(*np.diff(path, axis=0).T).sum() <= reference + np.sqrt(2) * cfg.costmap_resolution
    elif reference is not None:
        np.testing.assert_allclose(path, polyline(np.zeros(2), subgoal, cfg.costmap_resolution))


def test_global_plan_marks_only_non_moving_humans_and_goes_round_walls():
    planner = CoHANPlanner()
    goal = np.array([3.0, 0.0])
    walker = make_obs(peds=[[1.5, 0.0, -0.8, 0.0]], points=[[1.5 + 0.3 * np.cos(a), 0.3 * np.sin(a)]
                                                            for a in np.linspace(0, 2 * np.pi, 12)])
    np.testing.assert_allclose(planner.global_plan(walker.sanitized(), goal)[:, 1], 0.0, atol=1e-12)  # not marked
    standing = make_obs(peds=[[1.5, 0.0, 0.0, 0.0]])
    path = planner.global_plan(standing.sanitized(), goal)
    assert np.hypot(*(path - [1.5, 0.0]).T).min() > CoHANConfig().stopped_agent_radius  # round the marked disk
    ys = np.arange(-1.5, 0.51, 0.05)  # a wall across the way, open above y = 0.5
    wall = make_obs(points=np.stack([np.full_like(ys, 1.5), ys], 1))
    path = planner.global_plan(wall.sanitized(), goal)
    assert path[:, 1].max() > 0.5 + CoHANConfig().inscribed_radius - 0.1  # through the opening
    plan = planner.plan(wall)
    np.testing.assert_allclose(plan.info["global_plan"], path)
    assert plan.info["band"][:, 1].max() > 0.5  # the band initialised along the plan, not through the wall


# --- modes --------------------------------------------------------------------------------------------------------


def test_mode_machine_on_scripted_situations():
    cfg = CoHANConfig()
    m = ModeMachine(cfg)
    assert m.update(0.5, 0.0, np.inf, np.inf) is Mode.SINGLE  # nobody
    assert m.update(0.5, 0.0, 6.0, 6.0) is Mode.DUAL  # a moving visible human within 10 m
    assert m.update(0.5, 0.0, 11.0, 11.0) is Mode.SINGLE  # beyond 10 m
    assert m.update(0.5, 0.0, 2.0, np.inf) is Mode.SINGLE  # near, but not moving (or not visible)
    # stuck near a human: 2 s of history with < 0.12 m progress
    m.reset()
    modes = [m.update(0.0, 0.0, 2.0, 2.0) for _ in range(21)]
    assert modes[:19] == [Mode.DUAL] * 19 and modes[20] is Mode.VELOBS  # the trail is full after 20 cycles
    m.reset()
    modes = [m.update(0.05, 0.0, 2.0, 2.0) for _ in range(25)]  # 0.1 m in 2 s: still no progress
    assert Mode.VELOBS in modes
    m.reset()
    assert all(m.update(0.3, 0.0, 2.0, 2.0) is Mode.DUAL for _ in range(30))  # moving: never stuck
    m.reset()
    assert all(m.update(0.0, 0.0, 3.0, np.inf) is Mode.SINGLE for _ in range(30))  # stuck, nobody within 2.5 m
    # blocked: 20 stuck cycles in a row -> backoff, which lasts backoff_time when the robot does not move
    m.reset()
    modes = [m.update(0.0, 0.0, 2.0, 2.0) for _ in range(40)]
    first = modes.index(Mode.VELOBS)
    assert modes[first:first + 19] == [Mode.VELOBS] * 19 and modes[first + 19] is Mode.BACKOFF
    more = [m.update(0.0, 0.0, 2.0, 2.0) for _ in range(40)]
    assert (modes + more).count(Mode.BACKOFF) == round(cfg.backoff_time / cfg.control_dt)
    after = more[more.index(Mode.DUAL):] + [m.update(0.0, 0.0, 2.0, 2.0) for _ in range(20)]
    assert after[:19] == [Mode.DUAL] * 19  # then planning resumes with a fresh 2 s history
    # backoff ends early once the robot has reversed backoff_distance
    m.reset()
    for _ in range(40):
        mode = m.update(0.0, 0.0, 2.0, 2.0)
    assert mode is Mode.BACKOFF
    steps = 0
    while m.update(-0.4, 0.0, 2.0, 2.0) is Mode.BACKOFF:
        steps += 1
    assert steps == 12  # 0.04 m a cycle: the 13th cycle has reversed 0.52 >= 0.5 m


def test_planner_modes_follow_the_observation():
    planner = make_planner("cohan")
    assert planner.plan(make_obs(v=0.5)).info["mode"] == "single"
    dual = planner.plan(make_obs(peds=[[4.0, 0.5, -1.0, 0.0]], v=0.5))
    assert dual.info["mode"] == "dual" and len(dual.info["human_bands"]) == 1
    hb = dual.info["human_bands"][0]
    np.testing.assert_allclose(hb[-1, :2], [-0.5, 0.0], atol=1e-9)  # predicted to a point behind the robot
    behind = planner.plan(make_obs(peds=[[-3.0, 0.5, 1.0, 0.0]], v=0.5))
    assert behind.info["mode"] == "single"  # not in the front half-plane
    planner.reset()
    standing = make_obs(peds=[[1.5, 0.8, 0.0, 0.0]], v=0.0)
    modes = [planner.plan(standing).info["mode"] for _ in range(22)]
    assert modes[-1] == "velobs"  # not moving for 2 s beside a human (commands stay ~0: v is 0)


# --- robustness and config ----------------------------------------------------------------------------------------


def test_odd_observations_give_finite_commands_within_limits():
    planner, cfg = make_planner("cohan"), CoHANConfig()
    cases = [make_obs(v=0.0), make_obs(subgoal=(0.05, 0.0)), make_obs(subgoal=(-2.0, 1.0), v=0.3),
             make_obs(points=[[np.nan, 0.0], [0.5, np.inf]], peds=[[np.nan, 1.0, 0.0, 0.0], [2.0, 0.0, np.inf, 0.0]]),
             make_obs(points=[[0.2, 0.0]], v=0.4),  # a point inside the footprint
             make_obs(peds=[[0.3, 0.0, -1.0, 0.0], [0.35, 0.05, -1.0, 0.0]], v=0.4)]  # humans on top of the robot
    for obs in cases:
        planner.reset()
        plan = planner.plan(obs)
        assert np.all(np.isfinite(plan.coeffs)) and np.all(np.isfinite(plan.waypoints))
        if plan.command is not None:
            v, w = plan.command
            assert np.isfinite(v) and np.isfinite(w)
            assert abs(v - float(obs.velocity[0])) <= cfg.acc_lim_x * cfg.control_dt + 1e-9
            assert abs(w) <= cfg.acc_lim_theta * cfg.control_dt + 1e-9  # from a zero turn rate
            assert 0.0 <= v <= cfg.max_vel_x  # the default robot cannot reverse
    clean = make_obs(points=[[1.5, 0.3]], peds=[[3.0, 1.0, -0.5, 0.0]], v=0.4)
    dirty = make_obs(points=[[1.5, 0.3], [np.nan, 0.0]], peds=[[3.0, 1.0, -0.5, 0.0], [1.0, np.nan, 0.0, 0.0]], v=0.4)
    a, b = make_planner("cohan").plan(clean), make_planner("cohan").plan(dirty)
    assert a.command == b.command
    bad = make_obs(v=0.5)
    bad.velocity[0] = np.nan
    with pytest.raises(CrowdFMError, match="velocity"):
        planner.plan(bad)


@pytest.mark.parametrize("field, value", [("max_vel_x", 0.0), ("acc_lim_x", float("nan")), ("inner_iterations", 0),
                                          ("weight_obstacle", -1.0), ("dt_hysteresis", 0.2), ("solver", "ipopt"),
                                          ("num_agents", 9), ("fov", 200.0), ("backend", "fortran"),
                                          ("initial_path", "spline"), ("inflation_radius", 0.3),
                                          ("teb_init_skip_dist", -0.1)])
def test_bad_config_names_the_field_and_value(field, value):
    with pytest.raises(ConfigError, match=f"CoHANConfig.{field}.*{value}"):
        CoHANConfig(**{field: value})


def test_registered_and_commands_respect_the_robot():
    assert "cohan" in available_planners()
    assert isinstance(make_planner("cohan"), CoHANPlanner)
    from crowdfm.robot import RobotSpec
    slow = CoHANPlanner(CoHANConfig(robot=RobotSpec(v_max=0.3)))
    assert slow.plan(make_obs(v=0.3)).command[0] <= 0.3
    assert isinstance(Band(np.zeros((2, 3)), np.ones(1)).times, np.ndarray)
