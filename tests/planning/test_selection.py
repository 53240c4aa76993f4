"""Costs (planning/selection.py) and obstacle sets (planning/obstacles.py) against plain loop references."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning import selection
from crowdfm.planning.obstacles import build_obstacles, nearest_rows, predict
from crowdfm.planning.selection import Clearance, CostConfig, CostFunction, SafetyModel, free_first
from crowdfm.robot import RobotSpec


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
    distance = robot + radii  # (O,) required centre distance per slot
    P, Ob, Ma, D = (t.numpy() for t in (positions, obs, mask, distance))
    sq = np.zeros(len(P))
    clear = np.full(len(P), np.inf)
    for b, m, k, dist in loop_pairs(P, Ob, Ma):
        sq[b] += max(0.0, 1 - dist**2 / D[m] ** 2) ** 2
        clear[b] = min(clear[b], dist - D[m])
    np.testing.assert_allclose(selection.collision_cost(positions, obs, mask, distance).numpy(), np.sqrt(sq), atol=1e-12)
    np.testing.assert_allclose(selection.min_clearance(positions, obs, mask, distance).numpy(), clear, atol=1e-12)


def test_clearance_and_collision_cost_without_obstacles():
    positions = torch.zeros(3, 5, 2)
    empty = torch.zeros(1, 0, 5, 2)
    none = torch.zeros(1, 0, dtype=bool)
    assert torch.all(selection.min_clearance(positions, empty, none, torch.zeros(0)) == float("inf"))
    assert torch.all(selection.collision_cost(positions, empty, none, torch.zeros(0)) == 0)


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
    np.testing.assert_allclose(selection.path_deviation(t(positions), t(path)).numpy(), dev, atol=1e-12)
    np.testing.assert_allclose(selection.smoothness_cost(t(acc)).numpy(), smooth, atol=1e-12)
    np.testing.assert_allclose(selection.goal_cost(t(positions), t(target)).numpy(), goal, atol=1e-12)
    point = selection.path_deviation(t(positions), t(path[:1])).numpy()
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
    s = build_obstacles(obs, num_static=3, dtype=torch.float64)
    assert s.num_static == 3 and s.states.shape == (6, 4)
    np.testing.assert_allclose(s.states[:3, :2].numpy(), [[-0.5, 0.0], [1.0, 0.0], [0.0, 2.0]])
    assert torch.all(s.states[:3, 2:] == 0)
    np.testing.assert_array_equal(s.mask.numpy(), [True, True, True, True, False, False])
    body = SafetyModel(ped_radius=0.2, point_radius=0.0, projection=Clearance(ped=0.15, point=0.1)).body(s, "projection")
    np.testing.assert_allclose(body.numpy(), [0.1, 0.1, 0.1, 0.35, 0.35, 0.35])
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
    assert s.states.shape == (2, 7, 4) and s.mask.shape == (2, 7)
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


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n_pts=st.integers(0, 7), n_peds=st.integers(0, 3),
       num_static=st.one_of(st.none(), st.integers(0, 12)), num_dynamic=st.one_of(st.none(), st.integers(0, 6)),
       ghost=st.sampled_from([0.0, 0.6]), dirty=st.booleans())
def test_nearest_of_the_full_set_is_building_it_again(seed, n_pts, n_peds, num_static, num_dynamic, ghost, dirty):
    """ObstacleSet.nearest (the planners build the full set once a cycle and cut it) gives exactly the tensors of
    build_obstacles with those sizes: ties (repeated points), ghosts, NaN rows and padding included."""
    rng = np.random.default_rng(seed)
    pts = np.round(rng.uniform(-3, 3, (n_pts, 2)), 1)  # rounded: equal distances occur
    peds = np.round(rng.uniform(-3, 3, (n_peds, 4)), 1)
    obs = observation(pts, peds)
    if dirty and n_pts:
        obs.points[0] = [np.nan, 0.0]
    obs.points[7] = [0.2, 0.0]  # a padded slot with a value (masked)
    full = build_obstacles(obs, ghost_radius=ghost)
    cut, direct = full.nearest(num_static, num_dynamic), build_obstacles(obs, num_static, num_dynamic, ghost_radius=ghost)
    assert cut.num_static == direct.num_static
    assert torch.equal(cut.states, direct.states) and torch.equal(cut.mask, direct.mask)


def test_nearest_rejects_bad_sizes():
    full = build_obstacles(observation([[1.0, 0.0]], []))
    with pytest.raises(CrowdFMError, match="num_dynamic must be None or an integer >= 0, got -1"):
        full.nearest(2, -1)


def test_sanitized_of_a_clean_observation_shares_its_arrays_and_a_dirty_one_is_copied():
    clean = observation([[1.0, 0.0]], [[2.0, 0.0, 0.1, 0.0]])
    again = clean.sanitized()
    assert again is not clean and again.points is clean.points  # nothing to mask: a shallow copy
    for name, value in clean.as_dict().items():
        np.testing.assert_array_equal(getattr(again, name), value)
    dirty = observation([[1.0, 0.0]], [])
    dirty.points[5] = [3.0, 3.0]  # a value in a padded (masked) row is zeroed in the copy, not in the original
    out = dirty.sanitized()
    assert out.points is not dirty.points and not out.points[5].any() and dirty.points[5].any()
    dirty.peds[0], dirty.peds_mask[0] = [np.nan, 0.0, 0.0, 0.0], True  # a NaN track is masked in the copy
    out = dirty.sanitized()
    assert not out.peds_mask[0] and dirty.peds_mask[0] and not out.peds[0].any()
    clean.velocity[0] = np.nan  # the robot's state is checked on the fast path too
    with pytest.raises(CrowdFMError, match="velocity"):
        clean.sanitized()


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


# -------------------------------------------------------------------------------------------------- safety model
def test_safety_model_defaults_derive_from_the_worlds_contact_rule():
    """Contact: robot radius + pedestrian body = the world's collision distance; each use adds its margin."""
    from crowdfm.sim.world import WorldConfig

    world, safety, robot = WorldConfig(), SafetyModel(), RobotSpec()
    assert robot.radius + safety.ped_radius == pytest.approx(world.ped_collision_distance)
    s = build_obstacles(observation([[1.0, 0.0]], [[2.0, 0.0, 0.0, 0.0]]), num_static=1, num_dynamic=1)
    want = {"projection": [0.4, 0.65], "free": [0.3, 0.55], "guidance": [0.6, 0.6]}
    for use, (point, ped) in want.items():
        np.testing.assert_allclose(safety.distance(s, use, robot).numpy(), [point, ped], rtol=1e-6)
    with pytest.raises(Exception, match="safety use"):
        safety.body(s, "brake")


@pytest.mark.parametrize("field, value", [("ped_radius", -0.1), ("point_radius", float("nan")), ("free", 0.1)])
def test_safety_model_rejects_bad_values(field, value):
    with pytest.raises(CrowdFMError, match=f"SafetyModel.{field}"):
        SafetyModel(**{field: value})


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6), K=st.integers(1, 9))
def test_free_first_orders_free_then_by_rank_in_torch_and_numpy(seed, K):
    rng = np.random.default_rng(seed)
    rank = rng.integers(0, 4, size=(3, K)).astype(float)  # ties on purpose: the order must be stable
    free = rng.random((3, K)) < 0.5
    for s in range(3):
        want = sorted(range(K), key=lambda k: (not free[s, k], rank[s, k], k))
        assert free_first(rank[s], free[s]).tolist() == want
        assert free_first(torch.as_tensor(rank[s]), torch.as_tensor(free[s])).tolist() == want
    assert free_first(rank, free).tolist() == [free_first(rank[s], free[s]).tolist() for s in range(3)]


def test_cost_function_scores_as_its_terms_and_tests_freedom_at_the_free_distance():
    """J = residual + weighted terms; a candidate is free when it keeps the "free" distance over the horizon."""
    from crowdfm.trajectory import DEFAULT_BASIS

    obs = observation([[2.0, 0.6]], [[3.0, -0.6, 0.0, 0.0]])  # 8 point slots, then 3 pedestrian slots
    config = CostConfig(desired_speed=0.8, w_smoothness=0.2, w_track=0.5, w_goal=1.5, w_collision=3.0)
    cost = CostFunction(config, SafetyModel(), RobotSpec())
    scene = cost.scene(obs)
    coeffs = torch.as_tensor(np.stack([DEFAULT_BASIS.straight_line((0, 0), np.array(end) / 5.0) for end in
                                       [(4.0, 0.0), (4.0, -1.2), (1.0, 0.0)]]), dtype=torch.float32)
    residual = torch.tensor([0.0, 0.5, 1.0])
    positions = DEFAULT_BASIS.positions_torch(coeffs)
    acc = DEFAULT_BASIS.accelerations(coeffs.numpy())
    ref = scene.reference
    assert torch.allclose(ref[1], torch.tensor([0.8 * 5.0, 0.0]))  # heading +x, desired speed x horizon
    want = (residual + 0.2 * selection.smoothness_cost(torch.as_tensor(acc, dtype=torch.float32))
            + 0.5 * selection.path_deviation(positions, ref) + 1.5 * selection.goal_cost(positions, ref[-1])
            + 3.0 * selection.collision_cost(positions, scene.positions, scene.obstacles.mask[None],
                                             torch.tensor([0.4] * 8 + [0.65] * 3)))
    torch.testing.assert_close(cost.score(coeffs, residual, scene), want)
    free, clearance = cost.collision_free(coeffs, scene)
    # straight ahead passes the pedestrian at 0.6 m (free distance 0.55) and the point at 0.6 m (free at 0.3);
    # the second passes the pedestrian at 0.3 m; the third stops 1 m ahead
    nearest = min(math.dist(p, (3.0, -0.6)) for p in positions[0].tolist())  # at the sample times
    assert clearance[0].item() == pytest.approx(nearest - 0.55, abs=1e-5) and free.tolist() == [True, False, True]


def test_cost_function_reference_is_capped_at_the_goal():
    obs = Observation.empty(goal=(2.0, 0.0))
    assert CostFunction().reference_end(obs).tolist() == pytest.approx([2.0, 0.0])


# -------------------------------------------------------------------------------------------------- Plan.safe
def loop_plan_clearance(coeffs, obs, horizon=1.0, robot=0.3, ped=0.2, point=0.0):
    """Slow reference: min over basis times t <= horizon, real points and tracks (constant velocity) of the centre
    distance minus the contact distance."""
    from crowdfm.trajectory import DEFAULT_BASIS

    pos = DEFAULT_BASIS.positions(np.asarray(coeffs, np.float64))
    best = np.inf
    for k, t in enumerate(DEFAULT_BASIS.times):
        if t > horizon + 1e-9:
            continue
        for p, m in zip(obs.points, obs.points_mask):
            if m:
                best = min(best, math.dist(pos[k], p) - robot - point)
        for q, m in zip(obs.peds, obs.peds_mask):
            if m:
                best = min(best, math.dist(pos[k], q[:2] + q[2:] * t) - robot - ped)
    return best


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), horizon=st.sampled_from([0.5, 1.0, 2.0]))
def test_plan_safety_matches_a_loop(seed, horizon):
    from crowdfm.planning.selection import plan_safety
    from crowdfm.trajectory import DEFAULT_BASIS

    rng = np.random.default_rng(seed)
    obs = observation(rng.uniform(-1, 3, (4, 2)), np.c_[rng.uniform(-1, 3, (2, 2)), rng.normal(0, 0.8, (2, 2))])
    coeffs = DEFAULT_BASIS.straight_line((0, 0), rng.uniform([0.2, -0.5], [1.0, 0.5])) + rng.normal(0, 0.1, (2, 11))
    coeffs[:, 0] = 0.0
    safe, clearance = plan_safety(coeffs, obs, SafetyModel(safe_horizon=horizon), RobotSpec())
    want = loop_plan_clearance(coeffs, obs, horizon)
    assert clearance == pytest.approx(want, abs=1e-6)
    if abs(want) > 1e-6:
        assert safe == (want >= 0)


def test_plan_safety_flags_contact_within_the_first_second_only():
    from crowdfm.planning.selection import plan_safety
    from crowdfm.trajectory import DEFAULT_BASIS

    ahead = DEFAULT_BASIS.straight_line((0, 0), (1.0, 0.0))  # 1 m/s straight ahead
    assert not plan_safety(ahead, observation([[0.8, 0.0]], []))[0]  # a wall point reached after 0.5 s
    assert plan_safety(ahead, observation([[1.8, 0.0]], []))[0]  # reached after 1.5 s: not this cycle's business
    assert not plan_safety(ahead, observation([], [[0.2, 0.0, 0.0, 0.0]]))[0]  # a pedestrian on the robot
    assert not plan_safety(np.full((2, 11), np.nan), observation([], []))[0]  # garbage is never safe


def test_dwa_moving_into_a_wall_it_touches_is_not_safe():
    """The probe's B4: points 0.2 m ahead (already inside the robot) at 0.3 m/s; and a pedestrian on the robot."""
    from crowdfm.planning.base import make_planner

    obs = observation(np.c_[np.full(5, 0.2), np.linspace(-0.4, 0.4, 5)], [])
    obs.velocity[:] = (0.3, 0.0)
    assert not make_planner("dwa").plan(obs).safe
    crowded = observation([], [[0.0, 0.0, 0.0, 0.0]])
    crowded.velocity[:] = (0.6, 0.0)
    for name in ("dwa", "sfm", "orca", "goal", "cem"):
        assert not make_planner(name).plan(crowded).safe, name


@pytest.mark.parametrize("name", ["goal", "dwa", "sfm", "orca", "cem", "cfm", "crowdfm"])
def test_every_planner_reports_safe_by_the_one_definition(name):
    from crowdfm.planning.base import make_planner
    from crowdfm.planning.selection import plan_safety

    rng = np.random.default_rng(7)
    planner = make_planner(name)
    config = getattr(planner, "config", None)
    safety, robot = getattr(config, "safety", SafetyModel()), getattr(config, "robot", RobotSpec())
    for _ in range(4):
        obs = observation(rng.uniform(-1, 4, (6, 2)), np.c_[rng.uniform(0, 4, (2, 2)), rng.normal(0, 0.8, (2, 2))])
        obs.velocity[:] = (rng.uniform(0, 1), 0.0)
        plan = planner.plan(obs)
        assert plan.safe == plan_safety(plan.coeffs, obs, safety, robot)[0], name


# -------------------------------------------------------------------------------------------------- ghosts
def test_points_on_tracked_pedestrians_are_left_out_with_a_ghost_radius():
    from crowdfm.planning.obstacles import near_tracks

    obs = observation([[2.0, 0.2], [2.3, 0.0], [4.0, 0.0], [1.0, 1.0]], [[2.0, 0.0, 0.0, 0.5]])
    np.testing.assert_array_equal(near_tracks(obs, 0.35)[:4], [True, True, False, False])
    kept = build_obstacles(obs, ghost_radius=0.35)
    static = kept.states[: kept.num_static][kept.mask[: kept.num_static]]
    assert sorted(map(tuple, static[:, :2].tolist())) == [(1.0, 1.0), (4.0, 0.0)]
    assert int(kept.mask[kept.num_static:].sum()) == 1  # the pedestrian stays, as a track
    assert int(build_obstacles(obs).mask[: kept.num_static].sum()) == 4  # radius 0 keeps every point


# -------------------------------------------------------------------------------------------------- tiers
def lines_to(ends, speed_time=5.0):
    from crowdfm.trajectory import DEFAULT_BASIS

    return torch.as_tensor(np.stack([DEFAULT_BASIS.straight_line((0, 0), np.array(e) / speed_time) for e in ends]),
                           dtype=torch.float32)


def test_select_prefers_a_margin_then_free_then_evades():
    """A pedestrian standing at (3, 0): the straight line hits it, a 0.8 m offset passes with 0.25 m beyond
    the free distance, a 1.5 m offset with much more."""
    obs = observation([], [[3.0, 0.0, 0.0, 0.0]])
    cands = lines_to([(5.0, 0.0), (5.0, 1.6), (5.0, 3.0)])  # (3, 2, 11)
    rank = torch.tensor([0.0, 1.0, 2.0])  # the straight line is best ranked
    plain = CostFunction(safety=SafetyModel())
    choice = plain.select(cands, rank, plain.scene(obs))
    assert (choice.index, choice.tier) == (1, "free")
    margin = CostFunction(safety=SafetyModel(prefer=0.5))
    choice = margin.select(cands, rank, margin.scene(obs))
    assert (choice.index, choice.tier) == (2, "margin")
    blocked = observation([], [[3.0, 0.0, 0.0, 0.0], [3.0, 1.2, 0.0, 0.0], [3.0, 2.4, 0.0, 0.0]])
    ranked = plain.select(cands, rank, plain.scene(blocked))
    assert (ranked.index, ranked.tier) == (0, "rank") and not ranked.free.any()
    evading = CostFunction(safety=SafetyModel(evade=True))
    scene = evading.scene(blocked)
    choice = evading.select(cands, rank, scene)
    assert choice.tier == "evade" and len(choice.candidates) == 4  # the straight stop is the last option
    score = evading.evasion(choice.candidates, scene)
    assert choice.index == int(torch.argmax(score))


def test_evasion_score_matches_a_loop_and_stop_brakes_at_a_max():
    from crowdfm.trajectory import DEFAULT_BASIS

    obs = observation([[2.5, 0.3]], [[3.0, -1.0, 0.0, 0.4]])
    obs.velocity[:] = (0.8, 0.0)
    cost = CostFunction(safety=SafetyModel(evade=True, evade_horizon=2.0, evade_slack=0.3))
    scene = cost.scene(obs)
    cands = lines_to([(5.0, 0.0), (4.0, -2.0), (3.0, 1.5)])
    got = cost.evasion(cands, scene).numpy()
    for c, g in zip(cands.numpy(), got):
        pos = DEFAULT_BASIS.positions(c.astype(np.float64))
        want = min(min(math.dist(pos[k], (2.5, 0.3)) - 0.3, math.dist(pos[k], (3.0, -1.0 + 0.4 * t)) - 0.55) + 0.3 * t
                   for k, t in enumerate(DEFAULT_BASIS.times) if t <= 2.0 + 1e-9)
        assert g == pytest.approx(want, abs=1e-4)
    stop = DEFAULT_BASIS.positions(cost.stop(scene).numpy().astype(np.float64))
    assert stop[-1, 0] == pytest.approx(0.8**2 / 2, abs=0.02) and np.abs(stop[:, 1]).max() < 1e-6  # 0.32 m


def test_evasion_without_slack_on_points_matches_a_loop():
    """`evade_slack_points=False`: the slack forgives later conflicts with pedestrians only; a wall counts in full."""
    from crowdfm.trajectory import DEFAULT_BASIS

    obs = observation([[2.5, 0.3]], [[3.0, -1.0, 0.0, 0.4]])
    obs.velocity[:] = (0.8, 0.0)
    cost = CostFunction(safety=SafetyModel(evade=True, evade_horizon=2.0, evade_slack=0.3, evade_slack_points=False))
    cands = lines_to([(5.0, 0.0), (4.0, -2.0), (3.0, 1.5)])
    got = cost.evasion(cands, cost.scene(obs)).numpy()
    for c, g in zip(cands.numpy(), got):
        pos = DEFAULT_BASIS.positions(c.astype(np.float64))
        want = min(min(math.dist(pos[k], (2.5, 0.3)) - 0.3, math.dist(pos[k], (3.0, -1.0 + 0.4 * t)) - 0.55 + 0.3 * t)
                   for k, t in enumerate(DEFAULT_BASIS.times) if t <= 2.0 + 1e-9)
        assert g == pytest.approx(want, abs=1e-4)
    with pytest.raises(CrowdFMError, match="evade_slack_points"):
        SafetyModel(evade_slack_points=0)


def test_an_escape_into_a_wall_is_not_forgiven_without_slack_on_points():
    """A wall 1.2 m to the left and a pedestrian closing from behind: with the slack on points the path into the
    wall (reaching it after 1.5 s) is forgiven 0.375 m of its overlap and scores above zero; without it, the wall
    counts in full and the path away from both scores better."""
    wall = [[x, 1.2] for x in np.linspace(-1.0, 3.0, 21)]
    obs = observation(wall, [[-1.0, 0.0, 1.4, 0.0]], num_points=24)
    obs.velocity[:] = (0.5, 0.0)
    into_wall, right = lines_to([(2.5, 4.0), (2.5, -4.0)])  # at the wall line after 1.5 s / away from both
    forgiving = CostFunction(safety=SafetyModel(evade=True, evade_slack=0.25))
    strict = CostFunction(safety=SafetyModel(evade=True, evade_slack=0.25, evade_slack_points=False))
    both = torch.stack([into_wall, right])
    loose, tight = forgiving.evasion(both, forgiving.scene(obs)), strict.evasion(both, strict.scene(obs))
    assert float(loose[0]) > 0.0 > float(tight[0]) and float(tight[0]) < float(loose[0]) - 0.3
    assert float(tight[1]) > 0.0 > float(tight[0])


def test_escapes_are_mirror_symmetric_unicycle_paths_within_the_limits():
    """Each escape manoeuvre starts at the robot, keeps within v_max and turns the way its heading says; the
    escape to -h is the mirror image of the one to +h (the unicycle has no side preference)."""
    from crowdfm.trajectory import DEFAULT_BASIS

    obs = observation([], [])
    obs.velocity[:] = (0.6, 0.0)
    cost = CostFunction(safety=SafetyModel(evade=True, escapes=True))
    escapes = cost.escapes(cost.scene(obs)).numpy().astype(np.float64)  # (A, 2, n+1)
    headings = [h for _ in selection.ESCAPE_SPEEDS for h in selection.ESCAPE_HEADINGS]
    assert escapes.shape == (len(headings), 2, DEFAULT_BASIS.num_coeffs)
    pos = DEFAULT_BASIS.positions(escapes)  # (A, N, 2)
    assert np.abs(pos[:, 0]).max() < 0.1  # they start at the robot (within the basis fit's smoothing, like the stop)
    steps = np.linalg.norm(np.diff(pos, axis=1), axis=-1) / np.diff(DEFAULT_BASIS.times)  # (A, N-1) speeds
    assert steps.max() < RobotSpec().v_max * 1.1
    for i, h in enumerate(headings):
        j = headings.index(-h, (i // len(selection.ESCAPE_HEADINGS)) * len(selection.ESCAPE_HEADINGS))
        assert np.allclose(pos[j] * [1, -1], pos[i], atol=1e-5)
        if abs(h) >= 30:
            assert np.sign(pos[i, -1, 1]) == np.sign(h) and abs(pos[i, -1, 1]) > 0.5


def test_escapes_win_the_evasion_when_candidates_and_the_stop_are_caught():
    """A pedestrian overtakes from behind at 1.4 m/s in the robot's lane: the slow straight candidates and the
    stop are all caught within 2 s; a sideways escape is not, so with `escapes` it is chosen, with a better
    evasion score than anything the candidates and the stop offer."""
    obs = observation([], [[-1.2, 0.0, 1.4, 0.0], [4.0, 0.0, -1.4, 0.0]])
    obs.velocity[:] = (0.4, 0.0)
    cands = lines_to([(1.0, 0.0), (1.5, 0.1), (0.5, -0.1)])  # (3, 2, 11): slow, straight on
    rank = torch.tensor([0.0, 1.0, 2.0])
    without = CostFunction(safety=SafetyModel(evade=True))
    with_escapes = CostFunction(safety=SafetyModel(evade=True, escapes=True))
    scene = without.scene(obs)
    old = without.select(cands, rank, scene)
    new = with_escapes.select(cands, rank, with_escapes.scene(obs))
    assert old.tier == new.tier == "evade"
    assert len(new.candidates) == len(cands) + len(selection.ESCAPE_SPEEDS) * len(selection.ESCAPE_HEADINGS) + 1
    assert len(cands) <= new.index < len(new.candidates) - 1  # an escape, not a candidate or the stop
    assert new.option(len(cands)) == "escape" and old.option(len(cands)) in ("candidate", "stop")
    old_best = float(without.evasion(old.candidates, scene).max())
    assert float(with_escapes.evasion(new.candidates[new.index:new.index + 1], scene)[0]) > old_best + 0.2
    assert torch.equal(new.candidates[-1], old.candidates[-1])  # the stop is still the last option


def test_safety_model_escapes_must_be_a_bool():
    with pytest.raises(CrowdFMError, match="escapes"):
        SafetyModel(escapes=1)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), growth=st.floats(0.0, 0.5))
def test_free_test_margin_grows_with_look_ahead_around_pedestrians_only(seed, growth):
    """Clearance with `ped_growth` against a plain loop: the pedestrian's free distance is 0.55 + growth * t at
    basis time t, a point's stays 0.3."""
    from crowdfm.trajectory import DEFAULT_BASIS

    rng = np.random.default_rng(seed)
    point, ped = rng.uniform(-3, 3, 2), np.r_[rng.uniform(-3, 3, 2), rng.uniform(-1, 1, 2)]
    obs = observation([point], [ped])
    cost = CostFunction(safety=SafetyModel(ped_growth=growth))
    scene = cost.scene(obs)
    cands = lines_to(rng.uniform(-4, 4, (3, 2)))
    free, clearance = cost.collision_free(cands, scene)
    for c, got, ok in zip(cands.numpy(), clearance.numpy(), free.numpy()):
        pos = DEFAULT_BASIS.positions(c.astype(np.float64))
        want = min(min(math.dist(pos[k], point) - 0.3,
                       math.dist(pos[k], ped[:2] + ped[2:] * t) - (0.55 + growth * t))
                   for k, t in enumerate(DEFAULT_BASIS.times))
        assert got == pytest.approx(want, abs=1e-4) and ok == (got >= 0)
