"""The two crowd models (issue 15, item 3): "pedsim" is today's crowd bit for bit; "body" also feels the robot's
disc, so that pedestrians do not walk into a standing robot; and the standing-robot measurement."""

import numpy as np

from crowdfm.robot import RobotSpec
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError
from crowdfm.sim.crowd import Crowd, CrowdConfig, robot_body_forces
from crowdfm.sim.scenario import AgentCluster, Scenario, Waypoint, load_scenario
from crowdfm.sim.standing import route_points, standing_trials, touch_rates
from crowdfm.sim.world import World, WorldConfig

DT = 0.025
PEDSIM, BODY = CrowdConfig(), CrowdConfig(robot_interaction="body")
CONTACT = WorldConfig().ped_collision_distance  # 0.5 m centre distance
ROBOT = np.array([15.0, 20.0])


def box(clusters, waypoints, corridor: float | None = None, size: float = 40.0) -> Scenario:
    """A walled square; with `corridor`, two more walls make a corridor of that width along y = 20."""
    s = size
    walls = [[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]]
    if corridor:
        walls += [[0, 20 - corridor / 2, s, 20 - corridor / 2], [0, 20 + corridor / 2, s, 20 + corridor / 2]]
    return Scenario("box", np.array(walls, dtype=float), {w.id: w for w in waypoints}, {}, list(clusters),
                    np.array([1.0, 20.0]), np.array([s - 1, 20.0]), (0, 0, s, s), "test")


def closest_approach(starts, waypoints, config, corridor=None, seconds=12.0, seed=0) -> float:
    """Lone agents (one cluster each, so no groups) start at `starts` and walk their waypoints' loop while the
    robot stands at ROBOT; the smallest centre distance to the robot over `seconds`."""
    route = [("waypoint", w.id) for w in waypoints]
    sc = box([AgentCluster(x, y, 1, 0, 0, 0, route) for x, y in starts], waypoints, corridor)
    crowd = Crowd(sc, np.random.default_rng(seed), config)
    closest = np.inf
    for _ in range(int(seconds / DT)):
        crowd.step(DT, robot_position=ROBOT, robot_velocity=np.zeros(2))
        closest = min(closest, np.linalg.norm(crowd.positions - ROBOT, axis=1).min())
    return closest


# ------------------------------------------------------------------------------------------- "pedsim" unchanged
def plaza_rollout(config: CrowdConfig, steps: int = 200) -> Crowd:
    """30 pedestrians of the plaza for `steps` steps, a robot crossing it at 0.3 m/s (they come within 1 m)."""
    crowd = Crowd(load_scenario("plaza"), np.random.default_rng(11), config)
    start, v = np.array([8.0, 10.0]), np.array([0.3, 0.0])
    for k in range(steps):
        crowd.step(DT, robot_position=start + k * DT * v, robot_velocity=v)
    return crowd


def test_pedsim_rollout_with_robot_equals_todays():
    """Recorded with the crowd as it was before the "body" model existed (commit ca7b4ce)."""
    crowd = plaza_rollout(PEDSIM)
    np.testing.assert_allclose(crowd.positions[:4], [
        [10.758625070970194, 7.793973885089328], [7.959532033331009, 8.631540366802032],
        [11.714144921638118, 7.191543197262481], [11.78226405920813, 6.277166699513509]], atol=1e-6)
    np.testing.assert_allclose(crowd.velocities[:4], [
        [0.26809207953124314, 0.9944483708557587], [-0.2168016508483719, 0.6764531472929255],
        [0.2869243827977787, 0.6916211620955138], [0.02352232077790168, 0.7484200635782284]], atol=1e-6)
    np.testing.assert_allclose(crowd.positions.sum(0), [290.4456692722177, 362.42714891717753], atol=1e-5)
    np.testing.assert_allclose(crowd.velocities.sum(0), [1.565486647345287, -8.684980826897373], atol=1e-5)


def test_pedsim_is_body_with_the_term_switched_off_and_body_differs():
    pedsim = plaza_rollout(PEDSIM)
    off = plaza_rollout(CrowdConfig(robot_interaction="body", body_weight=0.0))
    np.testing.assert_array_equal(pedsim.positions, off.positions)  # bit for bit
    np.testing.assert_array_equal(pedsim.velocities, off.velocities)
    body = plaza_rollout(BODY)
    assert not np.allclose(pedsim.positions, body.positions)  # the term acts here (someone came within 1 m)


def test_body_without_a_robot_is_pedsim():
    a, b = (Crowd(load_scenario("plaza"), np.random.default_rng(3), c) for c in (PEDSIM, BODY))
    for _ in range(80):
        a.step(DT)
        b.step(DT)
    np.testing.assert_array_equal(a.positions, b.positions)


# ------------------------------------------------------------------------------------------------ micro-tests
@pytest.mark.parametrize("seed", [0, 1])
def test_lone_pedestrian_head_on_with_its_waypoint_behind_the_robot(seed):
    # the waypoint 0.6 m behind the robot pulls the pedestrian straight at it (PEDSIM: 0.55 m, and 0.4 m walking
    # back and forth)
    wps = [Waypoint("behind", 15.6, 20.0, 0.3), Waypoint("home", 5.0, 20.0, 0.5)]
    assert closest_approach([(5.0, 20.0)], wps, BODY, seed=seed) >= CONTACT + 0.1


def test_lone_pedestrian_in_a_corridor_passes_the_robot():
    # a 2.5 m corridor (1.1 m beside the robot): PEDSIM's pedestrian squeezes by at 0.44 m centre distance
    wps = [Waypoint("far", 30.0, 20.0, 1.0)]
    assert closest_approach([(5.0, 20.0)], wps, PEDSIM, corridor=2.5) < CONTACT
    assert closest_approach([(5.0, 20.0)], wps, BODY, corridor=2.5) >= CONTACT


def test_in_a_2_m_corridor_the_body_crowd_squeezes_by_at_about_contact():
    # 0.7 m beside the robot, PEDSIM's wall force (agentRadius 0.35 m) and the cushion balance at 0.50 m: the
    # calibrated crowd is cautious, not untouchable (PEDSIM: 0.29 m)
    wps = [Waypoint("far", 30.0, 20.0, 1.0)]
    pedsim = closest_approach([(5.0, 20.0)], wps, PEDSIM, corridor=2.0)
    body = closest_approach([(5.0, 20.0)], wps, BODY, corridor=2.0)
    assert pedsim < 0.35 and CONTACT - 0.05 < body < CONTACT + 0.1


def test_lone_pedestrian_30_degrees_off_axis():
    # walks at 30 degrees to the x axis toward a waypoint just past the robot: bearing 30 deg to the robot's
    # side of its path
    wps = [Waypoint("past", 15.52, 20.3, 0.3)]
    start = (15.0 - 8.66, 20.0 - 5.0)
    assert closest_approach([start], wps, BODY) >= CONTACT + 0.1


@pytest.mark.parametrize("corridor", [None, 2.5])
def test_three_in_file_do_not_reach_the_robot(corridor):
    starts = [(5.0, 20.0), (4.2, 20.0), (3.4, 20.0)]
    wps = [Waypoint("behind", 15.6, 20.0, 0.3)] if corridor is None else [Waypoint("far", 30.0, 20.0, 1.0)]
    if corridor:
        assert closest_approach(starts, wps, PEDSIM, corridor=corridor) < CONTACT  # today: walked into
    assert closest_approach(starts, wps, BODY, corridor=corridor) >= CONTACT + (0.0 if corridor else 0.05)


# ----------------------------------------------------------------------------------------------- the force
def test_body_force_is_finite_bounded_and_zero_beyond_its_range():
    c = BODY
    r = np.linspace(0.0, RobotSpec().radius + c.body_range + 1.0, 2001)  # centre distances, including 0
    ang = np.linspace(0, 7, len(r))
    p = ROBOT + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (N, 2)
    f = robot_body_forces(p, ROBOT, c)
    mag = np.linalg.norm(f, axis=1)
    assert np.all(np.isfinite(f))
    assert mag.max() <= c.body_weight * np.exp(c.radius / c.body_sigma) * (1 + 1e-12)
    beyond = r > RobotSpec().radius + c.body_range
    assert np.all(f[beyond] == 0) and np.all(mag[~beyond & (r > 0)] > 0)
    assert np.all(f[r == 0] == 0)  # no direction at the centre
    inside = (r > 0) & (r <= RobotSpec().radius)
    np.testing.assert_allclose(mag[inside], c.body_weight * np.exp(c.radius / c.body_sigma))
    outside = ~beyond & (r > RobotSpec().radius)
    assert np.all(np.diff(mag[outside]) < 0)  # decays with the distance from the disc
    # PEDSIM's obstacle form at the contact distance: weight * exp(-(0.5 - 0.3 - 0.35) / sigma)
    one = robot_body_forces(ROBOT[None] + [[CONTACT, 0.0]], ROBOT, c)[0]
    np.testing.assert_allclose(one, [c.body_weight * np.exp(-(CONTACT - RobotSpec().radius - c.radius) / c.body_sigma), 0])
    off = robot_body_forces(p, ROBOT, c, active=np.zeros(len(p), dtype=bool))
    assert np.all(off == 0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-2, 2), st.floats(-2, 2))
@example(0.0, 0.0, 0.0, 2.240874888738773e-160)  # the robot 2e-160 m from the pedestrian
def test_body_force_points_away_from_the_robot(px, py, rx, ry):
    p, robot = np.array([[px, py]]), np.array([rx, ry])
    f = robot_body_forces(p, robot, BODY)[0]
    away = p[0] - robot
    assert np.all(np.isfinite(f))
    if np.linalg.norm(f) > 0:
        # parallel to p - robot, not against it; both scaled to a largest component of 1 first, so that the check
        # itself does not underflow when the robot is within 1e-155 m of the pedestrian (|away|^2 is subnormal)
        a, g = away / np.abs(away).max(), f / np.abs(f).max()
        assert g @ a / (np.linalg.norm(g) * np.linalg.norm(a)) > 1 - 1e-9


def test_config_validation_names_field_and_value():
    with pytest.raises(ConfigError, match="CrowdConfig.robot_interaction must be one of pedsim, body, got 'walls'"):
        CrowdConfig(robot_interaction="walls")
    with pytest.raises(ConfigError, match="CrowdConfig.robot_interaction .* got None"):
        CrowdConfig(robot_interaction=None)
    with pytest.raises(ConfigError, match="CrowdConfig.body_sigma must be a positive finite number, got 0"):
        CrowdConfig(body_sigma=0)
    with pytest.raises(ConfigError, match="CrowdConfig.body_weight must be a non-negative finite number, got -1"):
        CrowdConfig(body_weight=-1.0)
    with pytest.raises(ConfigError, match="CrowdConfig.body_range must be a number, got '1'"):
        CrowdConfig(body_range="1")
    assert WorldConfig(crowd=CrowdConfig(robot_interaction="body")).crowd.robot_interaction == "body"


def test_world_runs_with_the_body_crowd():
    world = World(load_scenario("plaza"), WorldConfig(crowd=BODY))
    world.reset(seed=0)
    for _ in range(5):
        _, outcome = world.step(0.5, 0.0)
        assert outcome in (None, "success", "collision_pedestrian", "collision_wall")


# -------------------------------------------------------------------------------------- standing measurement
def test_route_points_are_evenly_spaced_along_the_path():
    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 6.0]])  # 10 m
    np.testing.assert_allclose(route_points(path, 4), [[2.0, 0.0], [4.0, 0.0], [4.0, 2.0], [4.0, 4.0]])
    with pytest.raises(ConfigError, match="path must hold at least one point"):
        route_points(np.zeros((0, 2)), 3)


def test_standing_trials_pair_the_models_and_count_touches():
    # a corridor with pedestrians walking back and forth through the robot's route
    wps = [Waypoint("w", 3.0, 20.0, 0.5), Waypoint("e", 37.0, 20.0, 0.5)]
    sc = box([AgentCluster(8.0, 20.0, 3, 2.0, 1.0, 0, [("waypoint", "e"), ("waypoint", "w")]),
              AgentCluster(32.0, 20.0, 3, 2.0, 1.0, 0, [("waypoint", "w"), ("waypoint", "e")])], wps, corridor=2.5)
    kw = dict(seeds=[0], points=2, warmup=1.0, horizon=6.0)
    pedsim, body = standing_trials(sc, PEDSIM, **kw), standing_trials(sc, BODY, **kw)
    assert len(pedsim) == len(body) == 2
    for a, b in zip(pedsim, body):
        assert (a.seed, a.point, a.position, a.skipped, a.placed_at) == (b.seed, b.point, b.position, b.skipped,
                                                                         b.placed_at)  # same crowd, same place
    rp, rb = touch_rates(pedsim, (3.0, 6.0)), touch_rates(body, (3.0, 6.0))
    assert rp[6.0]["touched"] == 2 and rb[6.0]["touched"] <= 1  # groups push each other in: cautious, not untouchable
    assert rp[3.0]["touched"] <= rp[6.0]["touched"] and rp[6.0]["trials"] + rp[6.0]["skipped"] == 2
    assert all((t.min_distance < CONTACT) == (t.first_contact is not None) for t in pedsim + body)
    assert standing_trials(sc, PEDSIM, **kw) == pedsim  # deterministic
    with pytest.raises(ConfigError, match="standing_trials horizon must be a positive finite number, got 0"):
        standing_trials(sc, PEDSIM, seeds=[0], horizon=0)
