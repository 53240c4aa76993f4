"""The classical baselines (goal, DWA, SFM, ORCA): behaviour on hand-built ego-frame observations, their
numerical pieces against plain references, limits and robustness, and short closed-loop runs."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.baselines.common import SteerConfig, arc_poses, dynamic_window, pursuit_path, steer
from crowdfm.planning.baselines.dwa import DWAConfig, distance_to_peds, distance_to_points, first_contact
from crowdfm.planning.baselines.orca import ORCAConfig, linear_program2, linear_program3, orca_halfplanes
from crowdfm.planning.baselines.sfm import SFMConfig, ellipse
from crowdfm.planning.controller import Controller
from crowdfm.planning.selection import plan_safety
from crowdfm.robot import RobotSpec
from crowdfm.sim.robot import Robot
from crowdfm.trajectory import DEFAULT_BASIS

PLANNERS = ["goal", "dwa", "sfm", "orca"]
AVOIDERS = ["dwa", "sfm", "orca"]
ROBOT = RobotSpec()


def make_obs(points=(), peds=(), subgoal=(3.0, 0.0), v=0.0) -> Observation:
    """An ego-frame observation with the given points (S, 2) and pedestrians (M, 4), padded to 100 / 10."""
    obs = Observation.empty(goal=subgoal, velocity=(v, 0.0))
    points, peds = np.asarray(points, np.float32).reshape(-1, 2), np.asarray(peds, np.float32).reshape(-1, 4)
    obs.points[: len(points)], obs.points_mask[: len(points)] = points, True
    obs.peds[: len(peds)], obs.peds_mask[: len(peds)] = peds, True
    return obs


def wall(x: float, y0: float, y1: float, spacing: float = 0.16) -> np.ndarray:
    """Points (S, 2) of a wall across the path at distance x."""
    ys = np.arange(y0, y1 + 1e-9, spacing)
    return np.stack([np.full_like(ys, x), ys], axis=1)


def min_distance(path: np.ndarray, points: np.ndarray) -> float:
    return float(np.linalg.norm(path[:, None] - points[None], axis=-1).min())


# --- behaviour on single observations -------------------------------------------------------------------------


@pytest.mark.parametrize("name", PLANNERS)
def test_open_space_heads_for_the_subgoal(name):
    ahead = make_planner(name).plan(make_obs(v=0.5))
    assert ahead.safe and ahead.command[0] > 0.5 and abs(ahead.command[1]) < 0.05  # (SFM, ORCA: keep-right bias)
    assert ahead.waypoints[-1, 0] > 2.5 and abs(ahead.waypoints[-1, 1]) < 0.1
    left = make_planner(name).plan(make_obs(subgoal=(0.5, 3.0), v=0.5))
    assert left.command[1] > 0.2 and left.waypoints[-1, 1] > 1.0  # turns left towards it
    right = make_planner(name).plan(make_obs(subgoal=(0.5, -3.0), v=0.5))
    assert right.command[1] < -0.2 and right.waypoints[-1, 1] < -1.0


@pytest.mark.parametrize("name", PLANNERS)
def test_plan_shapes_and_fit(name):
    plan = make_planner(name).plan(make_obs(points=wall(2.0, -0.5, 0.5), peds=[[3, 1, 0, -0.5]], v=0.7))
    assert plan.coeffs.shape == (2, 11) and plan.waypoints.shape == (DEFAULT_BASIS.num_samples, 2)
    np.testing.assert_allclose(plan.waypoints, DEFAULT_BASIS.positions(plan.coeffs))
    assert plan.timings["total"] > 0


def _ped_path(ped, times):
    return ped[:2] + times[:, None] * ped[2:]  # (T, 2) constant velocity


# Each avoider reacts within its own range: DWA checks 2.5 s arcs, ORCA's static horizon is 1 s (2.5 s for
# people), SFM's forces decay over 0.3 m; the goal planner never reacts.
@pytest.mark.parametrize("name, x", [("dwa", 1.5), ("orca", 0.9), ("sfm", 0.7)])
def test_obstacle_ahead_makes_avoiders_slow_or_turn(name, x):
    points = wall(x, -0.3, 0.3)
    obs = make_obs(points=points, subgoal=(3.0, 0.0), v=0.6)
    goal = make_planner("goal").plan(obs)
    assert goal.command == (pytest.approx(0.7), 0.0)  # speeds up straight ahead
    plan = make_planner(name).plan(obs)
    v, w = plan.command
    assert v < 0.65 or abs(w) > 0.1  # slows down or turns away
    early = DEFAULT_BASIS.times <= 2.5
    assert min_distance(plan.waypoints[early], points) > min_distance(goal.waypoints[early], points) + 0.02


@pytest.mark.parametrize("name, x", [("dwa", 3.0), ("orca", 2.5), ("sfm", 1.5)])
def test_pedestrian_ahead_makes_avoiders_slow_or_turn(name, x):
    ped = np.array([x, 0.0, -0.5, 0.0])  # walking straight at the robot
    obs = make_obs(peds=ped[None], subgoal=(4.0, 0.0), v=0.6)
    goal = make_planner("goal").plan(obs)
    assert goal.command == (pytest.approx(0.7), 0.0)
    plan = make_planner(name).plan(obs)
    v, w = plan.command
    assert v < 0.65 or abs(w) > 0.1
    early = DEFAULT_BASIS.times <= 2.5
    gap = lambda p: np.linalg.norm(p.waypoints[early] - _ped_path(ped, DEFAULT_BASIS.times[early]), axis=1).min()
    assert gap(plan) > gap(goal) + 0.02


def test_dwa_brakes_when_no_arc_is_admissible():
    angles = np.linspace(-np.pi / 2, np.pi / 2, 21)
    ring = 0.47 * np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (21, 2) a half ring ahead
    plan = make_planner("dwa").plan(make_obs(points=ring, v=1.0))  # too fast to stop before the ring ahead
    assert not plan.safe and plan.command is None and plan.info["num_admissible"] == 0
    assert Controller().command(plan) == (0.0, 0.0)
    assert np.all(np.diff(plan.waypoints[:, 0]) >= -1e-2) and plan.waypoints[-1, 0] <= 0.5 + 0.05  # braking path


def test_orca_unsafe_inside_an_obstacle():
    plan = make_planner("orca").plan(make_obs(points=[[0.1, 0.0]], v=0.0))
    assert not plan.safe and plan.command is None and Controller().command(plan) == (0.0, 0.0)


# --- numerical pieces against references ----------------------------------------------------------------------


@given(st.floats(0.0, 1.0), st.floats(-1.5, 1.5))
@settings(max_examples=40, deadline=None)
def test_arc_poses_match_robot_integration(v, w):
    times = np.arange(1, 21) * 0.1
    positions, headings = arc_poses(np.array([v]), np.array([w]), times)
    robot = Robot(RobotSpec(a_max=1e9, alpha_max=1e9))
    for k in range(len(times)):
        robot.step(v, w, 0.1)
        np.testing.assert_allclose(positions[0, k], robot.pose[:2], atol=1e-9)
        np.testing.assert_allclose(np.cos(headings[0, k] - robot.pose[2]), 1.0, atol=1e-9)


def test_dwa_distances_match_loop():
    rng = np.random.default_rng(0)
    positions, points, peds = rng.normal(size=(5, 7, 2)), rng.normal(size=(9, 2)), rng.normal(size=(7, 3, 2))
    to_points, to_peds = distance_to_points(positions, points), distance_to_peds(positions, peds)
    for a in range(5):
        for t in range(7):
            assert to_points[a, t] == pytest.approx(min(np.linalg.norm(positions[a, t] - p) for p in points), abs=1e-9)
            assert to_peds[a, t] == pytest.approx(min(np.linalg.norm(positions[a, t] - q) for q in peds[t]), abs=1e-9)
    assert np.all(np.isinf(distance_to_points(positions, np.zeros((0, 2)))))
    assert np.all(np.isinf(distance_to_peds(positions, np.zeros((7, 0, 2)))))


def test_first_contact_is_relative_to_the_start():
    samples = np.arange(5) * 0.5
    clearance = np.array([[1.0, 0.5, -0.1, -0.5, 0.2],  # crosses 0 at the third sample
                          [0.3, 0.4, 0.5, 0.6, 0.7],  # never
                          [-0.2, -0.1, -0.2, -0.3, 0.0]])  # starts inside the margin, gets deeper at the fourth
    np.testing.assert_array_equal(first_contact(clearance, samples), [1.0, np.inf, 1.5])


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=30, deadline=None)
def test_sfm_ellipse_gradient_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    rel, step = rng.uniform(-3, 3, size=(4, 2)), rng.uniform(-2, 2, size=(4, 2))
    (b, grad), h = ellipse(rel, step), 1e-6
    for axis in range(2):
        e = np.zeros(2)
        e[axis] = h
        fd = (ellipse(rel + e, step)[0] - ellipse(rel - e, step)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, axis], fd, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(ellipse(rel, 0 * step)[0], np.linalg.norm(rel, axis=1))  # no motion: circle
    # b is the semi-minor axis of the ellipse through the robot with foci at the pedestrian and its step
    total = np.linalg.norm(rel, axis=1) + np.linalg.norm(rel - step, axis=1)
    np.testing.assert_allclose(b**2, (total / 2) ** 2 - (np.linalg.norm(step, axis=1) / 2) ** 2)


def _in_vo(v, rel_pos, radius, tau):
    """Brute-force truncated velocity obstacle: v (P, 2) collides within tau if |p - v t| < r for a t in (0, tau].
    Returns the signed distance-like min over t of |v - p/t| - r/t (negative inside), (P,)."""
    s = np.linspace(1.0 / tau, 40.0, 4000)  # s = 1/t
    return (np.linalg.norm(v[:, None, :] - rel_pos[None, None, :] * s[None, :, None], axis=-1) - radius * s[None]).min(1)


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_orca_halfplane_is_the_smallest_exit_from_the_velocity_obstacle(seed):
    rng = np.random.default_rng(seed)
    radius, tau, resp = 0.6, 2.0, 0.5
    rel_pos = rng.uniform(-3, 3, size=2)
    if np.linalg.norm(rel_pos) < radius + 0.1:
        rel_pos *= (radius + 0.1 + rng.uniform(0, 2)) / np.linalg.norm(rel_pos)
    rel_vel, velocity = rng.uniform(-1.5, 1.5, size=2), rng.uniform(-1, 1, size=2)
    point, direction = orca_halfplanes(velocity, rel_pos[None], rel_vel[None], np.array([radius]), tau, 0.1, resp)
    u = (point[0] - velocity) / resp  # the change of relative velocity that leaves the VO
    np.testing.assert_allclose(np.linalg.norm(direction[0]), 1.0)
    assert abs(u @ direction[0]) < 1e-6 * max(1.0, np.linalg.norm(u))  # the line is normal to u
    # rel_vel + u lies on the VO boundary, and nothing nearer to rel_vel is on the other side
    assert abs(_in_vo((rel_vel + u)[None], rel_pos, radius, tau)[0]) < 2e-3
    inside = _in_vo(rel_vel[None], rel_pos, radius, tau)[0] < 0
    angles = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    ring = rel_vel + 0.97 * np.linalg.norm(u) * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    assert np.all((_in_vo(ring, rel_pos, radius, tau) < 0) == inside) or np.linalg.norm(u) < 1e-3
    # the admissible side is left of the direction
    if np.linalg.norm(u) > 1e-6:  # inside: u leaves the VO; outside: u reaches its boundary, admissible is away
        normal = np.array([-direction[0, 1], direction[0, 0]])
        np.testing.assert_allclose(normal, (1 if inside else -1) * u / np.linalg.norm(u), atol=1e-6)


def _random_lines(rng, n):
    """n random half-planes (points (n, 2), unit directions (n, 2)) around the speed disc."""
    angles = rng.uniform(0, 2 * np.pi, n)
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    normals = np.stack([-dirs[:, 1], dirs[:, 0]], axis=1)  # pointing into the admissible side
    points = -rng.uniform(-0.9, 0.6, n)[:, None] * normals  # offsets so that some sets are infeasible
    return points, dirs


def _grid(radius, num=401):
    g = np.linspace(-radius, radius, num)
    xy = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    return xy[(xy**2).sum(1) <= radius**2], g[1] - g[0]


@given(st.integers(0, 2**31 - 1), st.integers(1, 8))
@settings(max_examples=40, deadline=None)
def test_orca_linear_program_matches_grid_search(seed, n):
    rng = np.random.default_rng(seed)
    points, dirs = _random_lines(rng, n)
    opt = rng.uniform(-1.5, 1.5, 2)
    count, result = linear_program2(points, dirs, 1.0, opt)
    grid, h = _grid(1.0)
    violation = ((dirs[:, 0][None] * (points[:, 1][None] - grid[:, 1:2])) - dirs[:, 1][None] * (points[:, 0][None] - grid[:, :1]))
    feasible = grid[(violation <= 0).all(1)]
    if count == n:
        assert np.linalg.norm(result) <= 1.0 + 1e-9 and np.all(
            dirs[:, 0] * (points[:, 1] - result[1]) - dirs[:, 1] * (points[:, 0] - result[0]) <= 1e-9)
        if len(feasible):  # no feasible grid point is closer to the preferred velocity
            assert np.linalg.norm(result - opt) <= np.linalg.norm(feasible - opt, axis=1).min() + 1e-9
        # and it is no better than the grid allows: with every constraint relaxed by the grid spacing h, grid
        # points lie within h of the true optimum even when the feasible set is a thin sliver
        grid_r, _ = _grid(1.0 + h)
        viol_r = (dirs[:, 0][None] * (points[:, 1][None] - grid_r[:, 1:2])) - dirs[:, 1][None] * (points[:, 0][None] - grid_r[:, :1])
        relaxed = grid_r[(viol_r <= h).all(1)]
        assert np.linalg.norm(result - opt) >= np.linalg.norm(relaxed - opt, axis=1).min() - h
    else:
        assert len(feasible) == 0  # LP2 reports infeasible only when the grid finds nothing either
        # LP3 (nothing hard): minimises the largest violation, as the grid's min-max does
        result = linear_program3(points, dirs, 0, count, 1.0, result)
        worst = lambda v: np.max(dirs[:, 0] * (points[:, 1] - v[..., 1:2]) - dirs[:, 1] * (points[:, 0] - v[..., :1]), axis=-1)
        assert np.linalg.norm(result) <= 1.0 + 1e-6
        assert worst(result[None])[0] <= worst(grid).min() + 1e-6
        assert worst(result[None])[0] >= worst(grid).min() - 1.5 * h


# --- limits and robustness ------------------------------------------------------------------------------------


def _random_obs(rng) -> Observation:
    n_pts, n_peds = rng.integers(0, 101), rng.integers(0, 11)
    points = rng.uniform(-4, 4, size=(n_pts, 2))
    points[rng.random(n_pts) < 0.1] = np.nan
    peds = np.concatenate([rng.uniform(-4, 4, size=(n_peds, 2)), rng.uniform(-1.5, 1.5, size=(n_peds, 2))], axis=1)
    peds[rng.random(n_peds) < 0.1, rng.integers(0, 4)] = np.inf
    angle = rng.uniform(-np.pi, np.pi)
    return make_obs(points, peds, subgoal=3.0 * np.array([np.cos(angle), np.sin(angle)]), v=rng.uniform(0, 1))


@pytest.mark.parametrize("name", PLANNERS)
@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=15, deadline=None)
def test_commands_within_limits_and_outputs_finite(name, seed):
    rng = np.random.default_rng(seed)
    planner = make_planner(name)
    omega = 0.0
    for _ in range(3):  # several cycles, so the remembered turn rate varies
        obs = _random_obs(rng)
        plan = planner.plan(obs)
        assert np.all(np.isfinite(plan.coeffs)) and np.all(np.isfinite(plan.waypoints))
        if plan.costs is not None:
            assert not np.any(np.isnan(plan.costs))
        v_lo, v_hi, w_lo, w_hi = dynamic_window(float(obs.velocity[0]), omega, ROBOT, 0.1)
        assert plan.safe == plan_safety(plan.coeffs, obs)[0]  # the one definition of Plan.safe
        if plan.command is None:  # no admissible motion: a braking path; the robot turns as far towards 0 as it can
            assert not plan.info["feasible"]
            omega = float(np.clip(0.0, w_lo, w_hi))
            continue
        v, w = plan.command
        assert v_lo - 1e-9 <= v <= v_hi + 1e-9 and w_lo - 1e-9 <= w <= w_hi + 1e-9
        assert 0 <= v <= ROBOT.v_max and abs(w) <= ROBOT.omega_max
        omega = w


@pytest.mark.parametrize("name", PLANNERS)
def test_nonfinite_points_and_tracks_are_dropped(name):
    clean = make_obs(points=wall(1.5, -0.5, 0.5), peds=[[2.0, 1.0, 0.0, -0.5]], v=0.6)
    dirty = make_obs(points=np.concatenate([wall(1.5, -0.5, 0.5), [[np.nan, 0.0], [0.3, np.inf]]]),
                     peds=[[2.0, 1.0, 0.0, -0.5], [0.5, 0.0, np.nan, 0.0]], v=0.6)
    a, b = make_planner(name).plan(clean), make_planner(name).plan(dirty)
    assert a.command == b.command
    np.testing.assert_allclose(a.coeffs, b.coeffs)
    bad = make_obs(v=0.5)
    bad.velocity[0] = np.nan
    with pytest.raises(CrowdFMError, match="velocity"):
        make_planner(name).plan(bad)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: DWAConfig(num_v=1), "DWAConfig.num_v"),
        (lambda: DWAConfig(sim_time=-1.0), "DWAConfig.sim_time"),
        (lambda: DWAConfig(w_heading=float("nan")), "DWAConfig.w_heading"),
        (lambda: SFMConfig(anisotropy=1.5), "SFMConfig.anisotropy"),
        (lambda: SFMConfig(tau=0.0), "SFMConfig.tau"),
        (lambda: ORCAConfig(responsibility=0.0), "ORCAConfig.responsibility"),
        (lambda: ORCAConfig(time_horizon=float("inf")), "ORCAConfig.time_horizon"),
        (lambda: SteerConfig(stop_angle=0.1), "SteerConfig.stop_angle"),
    ],
)
def test_bad_config_names_the_field(build, match):
    with pytest.raises(ConfigError, match=match):
        build()


def test_pursuit_path_matches_a_robot_driven_by_steer():
    desired = np.array([0.3, 0.8])
    path = pursuit_path(lambda *_: desired, 0.4, -0.5, SteerConfig(), ROBOT, 0.1, np.arange(31) * 0.1)
    robot = Robot(ROBOT)
    robot.v, robot.omega = 0.4, -0.5
    for k in range(30):
        c, s = np.cos(robot.pose[2]), np.sin(robot.pose[2])
        local = np.array([c * desired[0] + s * desired[1], -s * desired[0] + c * desired[1]])
        robot.step(*steer(local, dynamic_window(robot.v, robot.omega, ROBOT, 0.1), SteerConfig(), ROBOT), 0.1)
        np.testing.assert_allclose(path[k + 1], robot.pose[:2], atol=1e-9)


def test_pursuit_path_respects_speed_limit_and_reset_clears_state():
    path = pursuit_path(lambda *_: np.array([0.0, 1.0]), 0.0, 0.0, SteerConfig(), ROBOT, 0.1, DEFAULT_BASIS.times)
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / np.diff(DEFAULT_BASIS.times)
    assert speed.max() <= ROBOT.v_max + 1e-6 and path[-1, 1] > 2.0  # turns left, then drives
    planner = make_planner("dwa")
    planner.plan(make_obs(subgoal=(0.0, 3.0)))
    assert planner._omega > 0
    planner.reset()
    assert planner._omega == 0.0


# --- closed loop ----------------------------------------------------------------------------------------------


def drive(name, points_world, peds_world, goal=(7.0, 0.0), steps=150, ignore_safe=False):
    """Run a planner through the controller on a Robot among static points and constant-velocity pedestrians.
    ignore_safe: drive the planner's own motion even where `Plan.safe` says the controller should brake.
    Returns (distance to goal at the end, min distance to a point, min distance to a pedestrian centre)."""
    planner, controller, robot = make_planner(name), Controller(), Robot()
    goal, peds = np.asarray(goal, float), np.asarray(peds_world, float).reshape(-1, 4).copy()
    min_point = min_ped = np.inf
    for _ in range(steps):
        c, s = np.cos(robot.pose[2]), np.sin(robot.pose[2])
        to_ego = lambda p: (p - robot.position) @ np.array([[c, -s], [s, c]])  # world -> ego (rows)
        rel_goal = to_ego(goal)
        dist = np.linalg.norm(rel_goal)
        if dist < 0.3:
            break
        pts = to_ego(points_world)
        ego_peds = np.concatenate([to_ego(peds[:, :2]), peds[:, 2:] @ np.array([[c, -s], [s, c]])], axis=1)
        obs = make_obs(pts[np.argsort(np.linalg.norm(pts, axis=1))[:100]], ego_peds,
                       subgoal=rel_goal * min(1.0, 3.0 / dist), v=robot.v)
        plan = planner.plan(obs)
        if ignore_safe:
            plan.safe = True
        robot.step(*controller.command(plan), 0.1)
        peds[:, :2] += 0.1 * peds[:, 2:]
        min_point = min(min_point, np.linalg.norm(points_world - robot.position, axis=1).min())
        if len(peds):
            min_ped = min(min_ped, np.linalg.norm(peds[:, :2] - robot.position, axis=1).min())
    return float(np.linalg.norm(goal - robot.position)), float(min_point), float(min_ped)


_ANGLES = np.linspace(0, 2 * np.pi, 12, endpoint=False)
PILLAR = np.array([3.5, 0.0]) + 0.3 * np.stack([np.cos(_ANGLES), np.sin(_ANGLES)], axis=1)  # (12, 2) on the way


@pytest.mark.parametrize("name", AVOIDERS)
def test_closed_loop_around_a_pillar(name):
    to_goal, to_point, _ = drive(name, PILLAR, [])
    assert to_goal < 0.5 and to_point > ROBOT.radius, (to_goal, to_point)


def test_closed_loop_goal_hits_the_pillar_unless_the_safety_net_brakes():
    """`goal` drives straight at the pillar; `Plan.safe` (contact within the first second) makes the controller
    brake before contact."""
    _, to_point, _ = drive("goal", PILLAR, [], ignore_safe=True)
    assert to_point < ROBOT.radius
    to_goal, to_point, _ = drive("goal", PILLAR, [])
    assert ROBOT.radius <= to_point < ROBOT.radius + 1.0 and to_goal > 1.0  # stopped in front of it


@pytest.mark.parametrize("name", AVOIDERS)
def test_closed_loop_crossing_pedestrian(name):
    far = np.array([[50.0, 50.0]])  # no static obstacles nearby
    crossing = [[3.0, -3.5, 0.0, 1.0]]  # reaches the robot's path when the robot does
    _, _, to_goal_planner_ped = drive("goal", far, crossing, ignore_safe=True)
    assert to_goal_planner_ped < 0.5  # without avoidance this is a collision
    to_goal, _, to_ped = drive(name, far, crossing)
    assert to_goal < 0.5 and to_ped > 0.5, (to_goal, to_ped)


@pytest.mark.parametrize("name", ["orca", "sfm"])  # DWA waits for a head-on walker (see dwa.py's limits)
def test_closed_loop_head_on_pedestrian(name):
    far = np.array([[50.0, 50.0]])
    head_on = [[7.0, 0.05, -0.8, 0.0]]
    assert drive("goal", far, head_on, ignore_safe=True)[2] < 0.5
    to_goal, _, to_ped = drive(name, far, head_on)
    assert to_goal < 0.5 and to_ped > 0.5, (to_goal, to_ped)
