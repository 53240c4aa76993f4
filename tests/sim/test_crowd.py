import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.paths import shared_subdir
from crowdfm.sim.crowd import Crowd, CrowdConfig, segments_cross, social_forces
from crowdfm.sim.scenario import AgentCluster, Queue, Scenario, Waypoint, load_scenario, nearest_walls

CFG = CrowdConfig()
DT = 0.025


def box_scenario(clusters, waypoints, queues=(), size=40.0) -> Scenario:
    s = size
    walls = np.array([[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]], dtype=float)
    return Scenario("box", walls, {w.id: w for w in waypoints}, {q.id: q for q in queues}, list(clusters),
                    np.array([1.0, 1.0]), np.array([s - 1, s - 1]), (0, 0, s, s), "test")


def reference_social_force(p, v, cfg, robot_p=None, robot_v=None):
    """Plain per-pair loop, written from libpedsim's Tagent::socialForce."""
    out = np.zeros_like(p)
    others = [(p[j], v[j], 1.0) for j in range(len(p))]
    if robot_p is not None:
        others.append((np.asarray(robot_p), np.asarray(robot_v), cfg.robot_distance_scale))
    for i in range(len(p)):
        fx = fy = 0.0
        for j, (pj, vj, scale) in enumerate(others):
            if j == i:
                continue
            if math.hypot(pj[0] - p[i][0], pj[1] - p[i][1]) > cfg.neighbour_range:
                continue
            dx, dy = (pj[0] - p[i][0]) / scale, (pj[1] - p[i][1]) / scale
            d = math.hypot(dx, dy)
            ex, ey = dx / d, dy / d
            ix, iy = cfg.social_lambda * (v[i][0] - vj[0]) + ex, cfg.social_lambda * (v[i][1] - vj[1]) + ey
            il = math.hypot(ix, iy)
            tx, ty = ix / il, iy / il
            theta = math.atan2(ey, ex) - math.atan2(ty, tx)
            theta = (theta + math.pi) % (2 * math.pi) - math.pi
            b = cfg.social_gamma * il
            fv = -math.exp(-d / b - (cfg.social_n_prime * b * theta) ** 2)
            fa = -(1.0 if theta >= 0 else -1.0) * math.exp(-d / b - (cfg.social_n * b * theta) ** 2)
            fx += fv * tx + fa * -ty
            fy += fv * ty + fa * tx
        out[i] = cfg.social_weight * fx, cfg.social_weight * fy
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 25), st.integers(0, 2**32 - 1), st.booleans())
def test_social_force_matches_pair_loop(n, seed, with_robot):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 14, (n, 2))  # some pairs beyond the 10 m range
    v = rng.normal(0, 1, (n, 2))
    robot = (rng.uniform(0, 14, 2), rng.normal(0, 1, 2)) if with_robot else (None, None)
    got = social_forces(p, v, CFG, robot_position=robot[0], robot_velocity=robot[1])
    np.testing.assert_allclose(got, reference_social_force(p, v, CFG, *robot), rtol=1e-9, atol=1e-9)


def test_social_force_repels_head_on_and_inactive_agents_are_ignored():
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 3.0]])
    v = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])
    f = social_forces(p, v, CFG, active=np.array([True, True, False]))
    assert f[0, 0] < 0 and f[1, 0] > 0  # each pushed back from the other
    assert np.all(f[2] == 0)
    np.testing.assert_allclose(f[:2], social_forces(p[:2], v[:2], CFG), atol=1e-15)


def test_single_agent_reaches_desired_speed_within_a_few_tau():
    sc = box_scenario([AgentCluster(5, 20, 1, 0, 0, 0, [("waypoint", "far")])], [Waypoint("far", 35, 20, 1)])
    crowd = Crowd(sc, np.random.default_rng(3))
    v0 = crowd.desired_speeds[0]
    for _ in range(int(4 * CFG.tau / DT)):
        crowd.step(DT)
    speed = np.linalg.norm(crowd.velocities[0])
    assert abs(speed - v0) < 0.05 * v0  # relaxation: 1 - e^-4 of the way, plus the small random force
    assert abs(crowd.velocities[0, 1]) < 0.1  # heading to the waypoint


def test_waypoint_cycling_and_speed_cap():
    sc = box_scenario([AgentCluster(10, 20, 1, 0, 0, 0, [("waypoint", "a"), ("waypoint", "b")])],
                      [Waypoint("a", 30, 20, 1), Waypoint("b", 10, 20, 1)])
    crowd = Crowd(sc, np.random.default_rng(0))
    xs = []
    for _ in range(int(60 / DT)):
        crowd.step(DT)
        xs.append(crowd.positions[0, 0])
        assert np.linalg.norm(crowd.velocities[0]) <= CFG.max_speed_factor * crowd.desired_speeds[0] + 1e-12
    assert crowd.completed[0] >= 3  # 20 m legs at ~1.3 m/s
    assert 28 < max(xs) < 30.5 and 9.5 < min(xs[200:]) < 12  # turns inside each arrival radius


def test_queue_serves_in_turn_then_releases():
    q = Queue("desk", 20, 20, 0.0)  # agents face +x: the line grows toward -x
    sc = box_scenario([AgentCluster(10, 20, 4, 2, 2, 0, [("queue", "desk"), ("waypoint", "exit")])],
                      [Waypoint("exit", 20, 35, 1)], [q])
    crowd = Crowd(sc, np.random.default_rng(1))
    longest, served_order = 0, []
    for _ in range(int(40 / DT)):
        crowd.step(DT)
        longest = max(longest, len(crowd.queue_lines[0]))
        served_order += [p for p in np.flatnonzero(crowd.completed >= 1) if p not in served_order]
        line = crowd.queue_lines[0]
        if len(line) >= 2:  # waiting agents stand in line behind the head, spaced
            assert crowd.positions[line[1], 0] < crowd.positions[line[0], 0]
    assert longest >= 2
    assert np.all(crowd.completed >= 1) and len(served_order) == 4


def test_elders_stand_and_robot_repels():
    sc = box_scenario([AgentCluster(20, 20, 1, 0, 0, 3, [("waypoint", "far")])], [Waypoint("far", 35, 20, 1)])
    crowd = Crowd(sc, np.random.default_rng(0))
    for _ in range(40):
        crowd.step(DT)
    np.testing.assert_allclose(crowd.positions[0], [20, 20])
    sc = box_scenario([AgentCluster(5, 20, 1, 0, 0, 0, [("waypoint", "far")])], [Waypoint("far", 35, 20, 1)])
    gaps = {}
    for robot in (False, True):
        crowd = Crowd(sc, np.random.default_rng(0))
        gap = np.inf
        for _ in range(int(25 / DT)):
            crowd.step(DT, *((np.array([15.0, 20.0]), np.zeros(2)) if robot else (None, None)))
            gap = min(gap, np.linalg.norm(crowd.positions[0] - [15, 20]))
        gaps[robot] = gap
    assert gaps[False] < 0.2 and gaps[True] > 0.5  # walks through the spot, or around the robot


def test_deterministic_given_rng():
    sc = load_scenario("plaza")
    a, b, c = (Crowd(sc, np.random.default_rng(s)) for s in (7, 7, 8))
    for _ in range(100):
        for crowd in (a, b, c):
            crowd.step(DT)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.allclose(a.positions, c.positions)


def test_spawn_in_boxes_clear_of_walls_and_each_other():
    sc = load_scenario("plaza")
    crowd = Crowd(sc, np.random.default_rng(0))
    assert crowd.valid.all() and crowd.positions.shape == (30, 2) and crowd.radii.shape == (30,)
    d = np.linalg.norm(crowd.positions[:, None] - crowd.positions[None], axis=-1) + np.eye(30) * 9
    assert d.min() >= CFG.spawn_spacing
    assert nearest_walls(crowd.positions, sc.walls)[2].min() > CFG.radius
    first = sc.agents[0]
    assert np.all(np.abs(crowd.positions[:first.n] - [first.x, first.y]) <= np.array([first.dx, first.dy]) / 2 + 1.0)
    assert 1.34 - 0.3 < crowd.desired_speeds.mean() < 1.34 + 0.3


def run_checks(scenario, seconds: float, seed: int = 0):
    """Simulate; return (min pedestrian distance, min wall distance, wall crossings, free-flow speed ratios,
    crowd)."""
    crowd = Crowd(scenario, np.random.default_rng(seed))
    min_ped, min_wall, crossings, ratios = np.inf, np.inf, 0, []
    for k in range(int(seconds / DT)):
        before = crowd.positions.copy()
        crowd.step(DT)
        crossings += int(segments_cross(before, crowd.positions, scenario.walls).sum())
        d = np.linalg.norm(crowd.positions[:, None] - crowd.positions[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        wall = nearest_walls(crowd.positions, scenario.walls)[2]
        min_ped, min_wall = min(min_ped, d.min()), min(min_wall, wall.min())
        if k * DT > 5:  # free flow: nobody within 3 m, no wall within 1 m
            free = (d.min(axis=1) > 3.0) & (wall > 1.0)
            ratios += list(np.linalg.norm(crowd.velocities[free], axis=1) / crowd.desired_speeds[free])
    return min_ped, min_wall, crossings, np.asarray(ratios), crowd


@pytest.mark.parametrize("name", ["plaza", "cumberland_35", "lobby_55"])
def test_fidelity_over_60_s(name):
    if name != "plaza" and shared_subdir("scenarios") is None:
        pytest.skip("shared PEDSIM scenarios not present")
    min_ped, min_wall, crossings, ratios, crowd = run_checks(load_scenario(name), 60.0)
    assert crossings == 0
    assert min_wall > 0.1
    assert min_ped > 0.28  # bodies may touch, never overlap deeply
    assert len(ratios) > 100 and 0.9 < np.median(ratios) < 1.1  # free-flow speed = drawn desired speed
    assert np.median(crowd.completed) >= 2 and np.mean(crowd.completed >= 1) >= 0.9  # they walk their loops


def test_bad_input():
    crowd = Crowd(load_scenario("corridor"), np.random.default_rng(0))
    with pytest.raises(CrowdFMError, match="dt must be a positive"):
        crowd.step(0.0)
    with pytest.raises(CrowdFMError, match="robot_position must be finite"):
        crowd.step(DT, robot_position=[np.nan, 0.0])
    with pytest.raises(ConfigError, match="CrowdConfig.tau must be a positive"):
        CrowdConfig(tau=0)
    with pytest.raises(ConfigError, match="CrowdConfig.speed_min=3"):
        CrowdConfig(speed_min=3)
    with pytest.raises(ConfigError, match="contact_weight must be a non-negative"):
        CrowdConfig(contact_weight=float("nan"))


def test_empty_crowd_steps():
    crowd = Crowd(load_scenario("corridor", agents=0), np.random.default_rng(0))
    crowd.step(DT, robot_position=[5.0, 1.5], robot_velocity=[1.0, 0.0])
    assert crowd.positions.shape == (0, 2) and crowd.time == DT
