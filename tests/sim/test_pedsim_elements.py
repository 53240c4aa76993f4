"""pedsim_ros's scenario elements beyond walls, waypoints, queues and agents (issue 22): <welcome>, unknown elements,
<attraction> (shopping), <source> (spawning), waypoint behaviour b (sinks), and worlds without a robot agent."""

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ScenarioError, ScenarioWarning
from crowdfm.sim import crowd as crowd_module
from crowdfm.sim import scenario as scenario_module
from crowdfm.sim.crowd import Crowd, CrowdConfig
from crowdfm.sim.endpoints import FAR_SHARE, auto_endpoints, candidate_cells
from crowdfm.sim.global_path import GlobalPlanner, OccupancyGrid
from crowdfm.sim.scenario import (
    MAX_ATTRACTIONS,
    MAX_CLUSTERS,
    AgentCluster,
    Attraction,
    Scenario,
    Waypoint,
    describe,
    finish_scenario,
    list_worlds,
    load_scenario,
    nearest_walls,
    parse_scenario_file,
)
from crowdfm.sim.world import World

BOX = "".join(f'<obstacle x1="{a}" y1="{b}" x2="{c}" y2="{d}"/>\n'
              for a, b, c, d in [(0, 0, 30, 0), (30, 0, 30, 30), (30, 30, 0, 30), (0, 30, 0, 0)])
ENDS = '<waypoint id="robot_start" x="2" y="2" r="1"/>\n<waypoint id="robot_goal" x="28" y="28" r="1"/>\n'


def write(tmp_path, body, root="scenario", name="world.xml"):
    path = tmp_path / name
    path.write_text(f'<?xml version="1.0"?>\n<{root}>\n{body}</{root}>\n')
    return path


def box(clusters, waypoints=(), attractions=(), size=40.0, spawn_period=5.0) -> Scenario:
    s = size
    walls = np.array([[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]], dtype=float)
    return Scenario("box", walls, {w.id: w for w in waypoints}, {}, list(clusters), np.array([1.0, 1.0]),
                    np.array([s - 1, s - 1]), (0, 0, s, s), "test", attractions={a.id: a for a in attractions},
                    spawn_period=spawn_period)


# ------------------------------------------------------------------------------------------------ reading
def test_welcome_root_loads_like_scenario(tmp_path):
    body = BOX + ENDS + ('<waypoint id="a" x="20" y="20" r="1"/>\n'
                         '<agent x="10" y="10" n="4" dx="2" dy="2" type="0"><addwaypoint id="a"/></agent>\n')
    welcome = load_scenario(write(tmp_path, body, root="welcome", name="w.xml"))
    scenario = load_scenario(write(tmp_path, body, name="s.xml"))
    assert welcome.num_pedestrians == scenario.num_pedestrians == 4
    np.testing.assert_array_equal(welcome.walls, scenario.walls)
    assert welcome.waypoints == scenario.waypoints and welcome.warnings == []


def test_unknown_elements_warn_naming_element_and_line_and_are_read_through(tmp_path):
    body = (BOX + ENDS + '<waypoint id="a" x="20" y="20" r="1"/>\n'  # lines 3-9
            '<layer name="people">\n'  # line 10
            '  <agent x="10" y="10" n="3" dx="2" dy="2" type="0"><addwaypoint id="a"/><note/></agent>\n'
            '</layer>\n')
    path = write(tmp_path, body)
    with pytest.warns(ScenarioWarning) as caught:
        s = parse_scenario_file(path)
    messages = [str(w.message) for w in caught]
    assert any(f"{path}:10: unknown element <layer> inside <scenario>" in m for m in messages)
    assert any(f"{path}:11: unknown element <note> inside <agent>" in m for m in messages)
    assert s.num_pedestrians == 3 and s.agents[0].route == [("waypoint", "a")]  # read through the unknown <layer>
    assert len(s.warnings) == 2


def test_many_unknown_elements_are_counted_in_one_more_warning(tmp_path, monkeypatch):
    monkeypatch.setattr(scenario_module, "MAX_UNKNOWN_WARNINGS", 3)
    path = write(tmp_path, BOX + ENDS + "<foo/>\n" * 10)
    with pytest.warns(ScenarioWarning):
        s = parse_scenario_file(path)
    assert len(s.warnings) == 4 and s.warnings[-1].endswith("7 more unknown elements ignored")


@pytest.mark.parametrize("body, match", [
    ('<attraction id="shop" x="5" y="5" width="2" height="2"/>',
     r":3: <attraction id='shop'> is missing attribute 'strength'"),
    ('<attraction id="shop" x="5" y="5" width="-2" height="2" strength="1"/>', r"width=-2.0.* must be >= 0"),
    (('<attraction id="s" x="5" y="5" width="2" height="2" strength="1"/>'
      '<attraction id="s" x="6" y="5" width="2" height="2" strength="1"/>'), "duplicate attraction id 's'"),
    ('<attraction id="s" x="five" y="5" width="2" height="2" strength="1"/>', r"attribute x='five' is not a number"),
    ('<waypoint id="w" x="5" y="5" r="1" b="3"/>', r"<waypoint id='w'> behaviour b=3 is unknown"),
    ('<waypoint id="w" x="5" y="5" r="1" b="sink"/>', r"attribute b='sink' is not a number"),
    ('<source x="5" y="5" n="2" dx="1" dy="1" type="2"/>', r"<source> type=2 \(the robot\) cannot spawn"),
    ('<source x="5" y="5" n="-1" dx="1" dy="1" type="0"/>', r"<source> n=-1.* must be >= 0"),
    ('<source x="5" y="5" n="1" dx="1" dy="1" type="0"><addwaypoint id="nowhere"/></source>',
     r"<addwaypoint id='nowhere'> names no known id"),
    (('<waypoint id="w" x="5" y="5" r="1"><attraction id="s" x="5" y="5" width="2" height="2" strength="1"/>'
      '</waypoint>'), r"<attraction> is not allowed inside <waypoint>"),
])
def test_malformed_known_elements_keep_precise_errors(tmp_path, body, match):
    path = write(tmp_path, body)
    with pytest.raises(ScenarioError, match=match) as err:
        parse_scenario_file(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_root_spawn_period_and_its_bounds(tmp_path):
    path = tmp_path / "w.xml"
    path.write_text(f'<scenario spawn_period="2.5">{BOX}{ENDS}</scenario>')
    assert parse_scenario_file(path).spawn_period == 2.5
    assert load_scenario(path, spawn_period=7).spawn_period == 7.0
    path.write_text(f'<scenario spawn_period="0">{BOX}{ENDS}</scenario>')
    with pytest.raises(ScenarioError, match=r"w.xml:1: <scenario> spawn_period must be a finite number of seconds"):
        parse_scenario_file(path)
    path.write_text(f'<scenario>{BOX}{ENDS}</scenario>')
    assert parse_scenario_file(path).spawn_period == 5.0  # pedsim_ros's default
    with pytest.raises(ScenarioError, match="spawn_period must be"):
        load_scenario(path, spawn_period=-1.0)


def test_size_limits_apply_to_the_new_elements(tmp_path, monkeypatch):
    monkeypatch.setattr(scenario_module, "MAX_ATTRACTIONS", 3)
    monkeypatch.setitem(scenario_module._LIMITS, "attraction", (3, "attractions"))
    body = BOX + ENDS + "".join(f'<attraction id="s{k}" x="5" y="5" width="1" height="1" strength="1"/>\n'
                                for k in range(4))
    with pytest.raises(ScenarioError, match=r":12: <attraction> is one too many: more than 3 attractions"):
        parse_scenario_file(write(tmp_path, body))
    # sources count as clusters and their pedestrians count too
    monkeypatch.setitem(scenario_module._LIMITS, "agent", (2, "agent clusters"))
    body = BOX + ENDS + '<agent x="5" y="5" n="1" dx="1" dy="1" type="0"/>\n' * 2 + \
        '<source x="5" y="5" n="1" dx="1" dy="1" type="0"/>\n'
    with pytest.raises(ScenarioError, match=r"<source> is one too many: more than 2 agent clusters"):
        parse_scenario_file(write(tmp_path, body))
    monkeypatch.setattr(scenario_module, "MAX_AGENTS", 5)
    body = BOX + ENDS + '<source x="5" y="5" n="6" dx="1" dy="1" type="0"/>\n'
    with pytest.raises(ScenarioError, match=r"<source> n=6 brings the pedestrians to 6, over the limit of 5"):
        parse_scenario_file(write(tmp_path, body))
    assert MAX_ATTRACTIONS >= 100 and MAX_CLUSTERS >= 100  # the real limits stay far above real worlds


# ---------------------------------------------------------------------------------------------- shopping
def reference_probability(position, attractions, dt) -> float:
    """pedsim_simulator's AgentStateMachine::doStateTransition, for one agent: the closest attraction's centre."""
    best, strength = math.inf, 0.0
    for a in attractions:
        d = math.hypot(position[0] - a.x, position[1] - a.y)
        if d < best:
            best, strength = d, a.strength
    if best >= 7.0:
        return 0.0
    return 0.02 * strength * (1 - best / 7.0) * dt


def test_shopping_starts_and_stops_at_pedsim_rates_over_many_steps():
    # standing agents (elders: desired speed 0, so they never move) on a grid around two attractions, one each
    # (1-agent clusters are 1-agent groups, so no shopping is inherited)
    attractions = [Attraction("shop", 20, 20, 4, 4, 5.0), Attraction("kiosk", 29, 20, 2, 2, 2.0)]
    points = [(x, y) for x in np.arange(12.0, 35.0, 1.5) for y in np.arange(13.0, 28.0, 1.5)]
    clusters = [AgentCluster(x, y, 1, 0.0, 0.0, 3) for x, y in points]
    cfg = CrowdConfig(neighbour_range=0.1)  # no social pairs to compute: the agents stand 1.5 m apart anyway
    crowd = Crowd(box(clusters, [Waypoint("w", 2, 2, 1)], attractions), np.random.default_rng(0), cfg)
    assert crowd.valid.all()
    np.testing.assert_array_equal(crowd.positions, points)
    dt = 0.4
    p = np.array([reference_probability(q, attractions, dt) for q in points])  # (P,) per step
    assert (p == 0).any() and (p > 0.01).any()
    starts = expected_starts = var_starts = stops = shopping_steps = 0.0
    for _ in range(700):
        before = crowd.shop.copy()
        crowd.step(dt)
        np.testing.assert_array_equal(crowd.positions, points)  # nobody moved
        eligible = before < 0
        started, stopped = eligible & (crowd.shop >= 0), ~eligible & (crowd.shop < 0)
        for i in np.flatnonzero(started):  # at the closest attraction
            x, y = points[i]
            assert crowd.shop[i] == np.argmin([math.hypot(x - a.x, y - a.y) for a in attractions])
        assert not np.any(started & (p == 0))  # nobody 7 m or farther from every attraction
        starts += started.sum()
        expected_starts += p[eligible].sum()
        var_starts += (p[eligible] * (1 - p[eligible])).sum()
        stops += stopped.sum()
        shopping_steps += (~eligible).sum()
    assert abs(starts - expected_starts) < 4 * math.sqrt(var_starts), (starts, expected_starts)
    q = 0.03 * dt  # chance per step of stopping
    expected_stops = q * shopping_steps
    assert expected_stops > 200
    assert abs(stops - expected_stops) < 4 * math.sqrt(shopping_steps * q * (1 - q)), (stops, expected_stops)


def test_groups_inherit_a_members_attraction_and_stop_with_it():
    # two standing agents in one group, both out of every attraction's reach: only inheritance makes them shop
    cfg = CrowdConfig(group_size_lambda=50.0, shop_leave_probability=0.0)
    attractions = [Attraction("far", 30, 30, 2, 2, 1.0), Attraction("near", 5, 25, 2, 2, 1.0)]
    crowd = Crowd(box([AgentCluster(10, 10, 2, 1.0, 1.0, 3)], [Waypoint("w", 2, 2, 1)], attractions),
                  np.random.default_rng(1), cfg)
    assert crowd.groups[0] == crowd.groups[1]
    crowd.shop[0] = 0  # member 0 shops at "far"
    crowd.step(0.1)
    assert crowd.shop.tolist() == [0, 0]  # member 1 joined it at the member's attraction, not the closest
    crowd.shop_lose[0] = True  # member 0 is told to stop (as when a member stops): it stops, and tells member 1
    crowd.step(0.1)
    assert crowd.shop.tolist() == [-1, 0] and crowd.shop_lose[1]
    crowd.step(0.1)
    assert crowd.shop.tolist() == [-1, -1]


def test_shoppers_walk_into_the_area_and_move_on_within_it():
    cfg = CrowdConfig(shop_probability=10.0, shop_leave_probability=0.0, shop_dwell=2.0)  # certain to shop, to stay
    area = Attraction("shop", 20, 30, 6, 2, 1.0)
    walkers = AgentCluster(20, 25, 3, 2.0, 1.0, 0, route=[("waypoint", "w")])
    crowd = Crowd(box([walkers], [Waypoint("w", 20, 37, 1)], [area]), np.random.default_rng(2), cfg)
    lo, hi = np.array([17.0, 29.0]), np.array([23.0, 31.0])
    targets = [set() for _ in range(3)]
    for _ in range(600):  # 60 s
        crowd.step(0.1)
        shopping = crowd.shop >= 0
        assert np.all((crowd.shop_target[shopping] >= lo) & (crowd.shop_target[shopping] <= hi))  # in the area
        for i in np.flatnonzero(shopping):
            targets[i].add(tuple(crowd.shop_target[i]))
    assert np.all(crowd.shop == 0) and crowd.completed.sum() == 0  # nobody walked on to its waypoint
    assert np.all((crowd.positions > lo - 1.0) & (crowd.positions < hi + 1.0))  # they stay at the shop
    assert all(len(t) > 1 for t in targets)  # and pick new points in it after the dwell time


# ------------------------------------------------------------------------------------------- sources and sinks
def test_a_source_spawns_n_every_period():
    source = AgentCluster(10, 10, 3, 4.0, 4.0, 1, route=[("waypoint", "far")], spawning=True)
    fixed = AgentCluster(30, 30, 2, 2.0, 2.0, 0, route=[("waypoint", "far")])
    crowd = Crowd(box([source, fixed], [Waypoint("far", 35, 5, 1)], spawn_period=2.5), np.random.default_rng(3))
    dt, counts = 0.025, {}
    for k in range(1, 321):  # 8 s
        crowd.step(dt, robot_position=np.array([11.0, 10.0]))
        counts[round(k * dt, 3)] = int(crowd.valid.sum())
    assert counts[2.475] == 5 and counts[2.5] == 5 and counts[2.525] == 8  # due at 2.5 s, added at the next step
    assert counts[4.975] == 8 and counts[5.025] == 11 and counts[7.475] == 11 and counts[7.525] == 14
    assert crowd.entered == 9 and crowd.spawn_missed.sum() == 0
    new = crowd.ids >= 5
    assert np.all(crowd.types[new] == 0) and np.all(crowd.cluster[new] == 0)  # adults (pedsim_ros), the source's route
    assert sorted(crowd.ids.tolist()) == list(range(14))


def test_spawned_pedestrians_keep_apart_from_others_and_the_robot():
    cfg = CrowdConfig()
    source = AgentCluster(10, 10, 4, 3.0, 3.0, 0, route=[("waypoint", "far")], spawning=True)
    crowd = Crowd(box([source], [Waypoint("far", 10, 10.5, 0.2)]), np.random.default_rng(4), cfg)
    robot = np.array([10.0, 10.0])
    for _ in range(8):
        old = crowd.positions[crowd.valid].copy()
        rows = len(crowd.valid)
        crowd._spawn_sources(robot)  # what step() does when a spawn is due, before anyone moves
        placed = crowd.positions[rows:]
        assert len(placed) + crowd.spawn_missed[0] > 0
        assert np.all(np.linalg.norm(placed - robot, axis=1) >= cfg.spawn_robot_clearance)
        for k, pos in enumerate(placed):
            others = np.concatenate([old, placed[:k]])
            assert np.all(np.linalg.norm(others - pos, axis=1) >= cfg.spawn_spacing)
        for _ in range(10):
            crowd.step(0.1, robot_position=robot)


def test_a_crowded_source_counts_what_it_cannot_place_and_warns_once(tmp_path):
    room = np.array([[0, 0, 2, 0], [2, 0, 2, 2], [2, 2, 0, 2], [0, 2, 0, 0]], dtype=float)
    scenario = Scenario("room", room, {"w": Waypoint("w", 1, 1, 0.3)}, {},
                        [AgentCluster(1, 1, 4, 1.0, 1.0, 0, route=[("waypoint", "w")], spawning=True)],
                        None, None, (0, 0, 2, 2), "room", spawn_period=0.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        crowd = Crowd(scenario, np.random.default_rng(5))
        for _ in range(40):
            crowd.step(0.05)
    runtime = [w for w in caught if "new pedestrians were not added" in str(w.message)]
    assert len(runtime) == 1 and "<source> cluster 0" in str(runtime[0].message)
    assert crowd.spawn_missed[0] > 4 and crowd.valid.sum() < 4 * 5


def test_a_sink_removes_an_agent_inside_its_radius_and_not_before():
    sink = Waypoint("exit", 30, 10, 1.5, behaviour=2)
    walker = AgentCluster(10, 10, 1, 0.0, 0.0, 0, route=[("waypoint", "exit")])
    crowd = Crowd(box([walker], [sink]), np.random.default_rng(6))
    distances = []
    while crowd.valid[0]:
        crowd.step(0.05)
        distances.append(float(np.linalg.norm(crowd.positions[0] - [30, 10])))
        assert crowd.time < 30
    assert distances[-1] < 1.5 and all(d >= 1.5 for d in distances[:-1])
    assert crowd.removed == 1 and crowd.completed[0] == 0  # removed, not moved on to its next waypoint


def test_only_a_sink_that_is_the_current_waypoint_removes():
    # the walker's first waypoint lies beyond the sink, on its way: passing through the sink does not remove it
    sink, beyond = Waypoint("exit", 20, 10, 1.5, behaviour=2), Waypoint("beyond", 30, 10, 1.0)
    walker = AgentCluster(10, 10, 1, 0.0, 0.0, 0, route=[("waypoint", "beyond"), ("waypoint", "exit")])
    crowd = Crowd(box([walker], [sink, beyond]), np.random.default_rng(7))
    passed = False
    while crowd.valid[0]:
        crowd.step(0.05)
        passed |= bool(np.linalg.norm(crowd.positions[0] - [20, 10]) < 1.5 and crowd.completed[0] == 0)
        assert crowd.time < 60
    assert passed and crowd.completed[0] == 1  # removed at the sink on the way back, after reaching "beyond"


def test_removed_rows_are_compacted_and_ids_persist(monkeypatch):
    monkeypatch.setattr(crowd_module, "COMPACT_MIN", 3)
    sink = Waypoint("exit", 14, 10, 1.0, behaviour=2)
    source = AgentCluster(8, 10, 3, 2.0, 2.0, 0, route=[("waypoint", "exit")], spawning=True)
    crowd = Crowd(box([source], [sink], spawn_period=1.0), np.random.default_rng(8))
    last: dict[int, np.ndarray] = {}
    compacted = False
    for _ in range(800):  # 20 s
        crowd.step(0.025)
        compacted |= len(crowd.valid) < crowd.entered + 3
        for pid, pos in zip(crowd.ids[crowd.valid], crowd.positions[crowd.valid]):
            if pid in last:  # a pedestrian's id follows it: no jumps between rows
                assert np.linalg.norm(pos - last[pid]) <= 0.025 * 1.3 * 2.0 + 1e-9
            last[pid] = pos
    assert compacted and crowd.removed > 10 and len(np.unique(crowd.ids)) == len(crowd.ids)
    assert np.all(np.diff(crowd.ids) > 0)


# ------------------------------------------------------------------------- the world, traces and the tracker
def test_world_observation_and_trace_follow_a_varying_crowd():
    from crowdfm.eval.metrics import episode_metrics
    from crowdfm.eval.trace import Trace, outcome_from_trace

    sink = Waypoint("exit", 14, 10, 1.0, behaviour=2)
    source = AgentCluster(8, 10, 3, 2.0, 2.0, 0, route=[("waypoint", "exit")], spawning=True)
    scenario = box([source], [sink], size=20.0, spawn_period=2.0)
    scenario.start, scenario.goal = np.array([11.0, 3.0]), np.array([18.0, 18.0])
    world = World(scenario)
    world.reset(seed=0)
    seen = []
    for _ in range(100):  # 10 s, the robot standing
        obs, outcome = world.step(0.0, 0.0)
        assert outcome is None
        live = world.crowd.valid.sum()
        assert obs.peds_mask.sum() == min(10, live)  # everyone is within the tracker's 10 m
        seen.append(int(live))
    assert max(seen) > 3 and world.crowd.removed > 0 and world.crowd.entered > 0 and len(set(seen)) > 2
    trace = Trace.from_frames(world.frames, walls=scenario.walls, goal=scenario.goal, robot_radius=0.3,
                              ped_collision_distance=0.5, goal_radius=1.0, time_limit=10.0, outcome="timeout",
                              shortest_path_length=1.0)
    assert trace.peds.shape[1] == world.crowd._next_id  # one column per pedestrian of the episode
    assert outcome_from_trace(trace) == "timeout"
    counts = episode_metrics(trace)["pedestrians"]
    most = max(int(f["ped_valid"].sum()) for f in world.frames)
    assert counts == {"start": 3, "max": most, "total": 3 + world.crowd.entered}
    np.testing.assert_array_equal(trace.ped_valid.sum(axis=1)[4::4], seen)  # the frames ending each control step
    for pid in range(trace.peds.shape[1]):  # each pedestrian is there for one stretch: from its spawn to its sink
        present = np.flatnonzero(trace.ped_valid[:, pid])
        assert len(present) and np.all(np.diff(present) == 1)


def test_fixed_crowds_give_the_same_trace_with_and_without_ids():
    from crowdfm.eval.trace import Trace

    world = World(load_scenario("corridor"))
    world.reset(seed=0)
    for _ in range(10):
        world.step(0.5, 0.0)
    kw = {"walls": world.scenario.walls, "goal": world.scenario.goal, "robot_radius": 0.3,
          "ped_collision_distance": 0.5, "goal_radius": 1.0, "time_limit": 150.0, "outcome": "timeout",
          "shortest_path_length": 1.0}
    with_ids = Trace.from_frames(world.frames, **kw)
    without = Trace.from_frames([{k: v for k, v in f.items() if k != "ped_ids"} for f in world.frames], **kw)
    np.testing.assert_array_equal(with_ids.peds, without.peds)
    np.testing.assert_array_equal(with_ids.ped_valid, without.ped_valid)


# -------------------------------------------------------------------------------------- automatic endpoints
def test_a_world_without_a_robot_gets_a_start_and_goal_far_apart_reproducibly():
    a, b = load_scenario("atrium", seed=3), load_scenario("atrium", seed=3)
    assert (a.start_from, a.goal_from) == ("auto", "auto")
    np.testing.assert_array_equal(a.start, b.start) and np.testing.assert_array_equal(a.goal, b.goal)
    picks = {tuple(np.round(load_scenario("atrium", seed=s).start, 2)) for s in range(6)}
    assert len(picks) > 1  # the seed chooses among the far places
    grid = OccupancyGrid.from_walls(a.walls, a.bounds, resolution=0.1, inflation=0.3)
    planner = GlobalPlanner(grid)
    cells = candidate_cells(a, grid)
    # the rule, against a plain search over every candidate: the goal is among the farthest from the start
    from_start = planner.cost_field(a.start)
    goal_cell = tuple(grid.cell_of(a.goal))
    assert cells[goal_cell] and from_start[goal_cell] >= FAR_SHARE * from_start[cells].max()
    # far apart: the double sweep's guarantee, half the largest path cost between candidates (a coarse set of them)
    longest = max(float(planner.cost_field(grid.centre_of(c))[cells].max()) for c in np.argwhere(cells)[::211])
    assert planner.cost(a.start, a.goal) >= FAR_SHARE * longest / 2
    World(a).reset(seed=0)  # reachable: the global planner finds a path


def test_auto_keeps_clear_of_walls_and_spawn_boxes_and_a_given_end():
    s = load_scenario("atrium", seed=1)
    for point in (s.start, s.goal):
        for c in s.agents:
            assert abs(point[0] - c.x) > c.dx / 2 + 0.5 or abs(point[1] - c.y) > c.dy / 2 + 0.5
    fixed = load_scenario("atrium", start=(8.0, 1.5), seed=1)
    assert fixed.start_from == "given" and fixed.goal_from == "auto"
    np.testing.assert_array_equal(fixed.start, [8.0, 1.5])
    assert np.linalg.norm(fixed.goal - fixed.start) > 8.0
    start, goal = auto_endpoints(s, 0, start=np.array([2.0, 2.0]), goal=np.array([14.0, 14.0]))
    np.testing.assert_array_equal(start, [2, 2]) and np.testing.assert_array_equal(goal, [14, 14])


def test_start_goal_sources_in_order(tmp_path):
    robot = '<agent x="3" y="4" n="1" dx="0" dy="0" type="2"/>\n'
    path = write(tmp_path, BOX + robot, name="robot_only.xml")
    assert describe(parse_scenario_file(path)) == "no robot goal"
    s = load_scenario(path)
    np.testing.assert_array_equal(s.start, [3, 4])
    assert (s.start_from, s.goal_from) == ("robot agent", "auto")
    s = load_scenario(write(tmp_path, BOX + ENDS + robot, name="both.xml"))
    assert (s.start_from, s.goal_from) == ("file", "file")
    s = load_scenario(write(tmp_path, BOX + ENDS, name="both2.xml"), start="auto")
    assert (s.start_from, s.goal_from) == ("auto", "file")
    with pytest.raises(ScenarioError, match="start must be two numbers X Y or 'auto', got 'far'"):
        load_scenario(write(tmp_path, BOX, name="none.xml"), start="far")


def test_the_shipped_worlds_with_the_new_elements_are_listed():
    worlds = list_worlds()
    arcade, atrium = load_scenario("arcade"), load_scenario("atrium")
    assert "arcade" in worlds and "atrium" in worlds
    assert arcade.attractions and any(c.spawning for c in arcade.agents) and arcade.varying
    assert any(w.behaviour == 2 for w in arcade.waypoints.values())
    assert atrium.robot_agent is None and atrium.start_from == "auto" and not atrium.varying


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), w=st.floats(8.0, 25.0), h=st.floats(6.0, 20.0), pillars=st.integers(0, 4))
def test_auto_endpoints_in_random_rooms_are_clear_reachable_far_and_reproducible(seed, w, h, pillars):
    rng = np.random.default_rng(seed)
    walls = [[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0]]
    for _ in range(pillars):  # 1 m square pillars inside the room
        x, y = rng.uniform(2, w - 3), rng.uniform(2, h - 3)
        walls += [[x, y, x + 1, y], [x + 1, y, x + 1, y + 1], [x + 1, y + 1, x, y + 1], [x, y + 1, x, y]]
    walls = np.array(walls, dtype=float)
    scenario = Scenario("room", walls, {"a": Waypoint("a", 1.0, 1.0, 1.0)}, {}, [], None, None, (0, 0, w, h), "room")
    picked = finish_scenario(scenario, seed=seed)  # validates both: on the map, the robot radius clear of walls
    for point in (picked.start, picked.goal):
        assert nearest_walls(point[None], walls)[2][0] > 0.3 + 0.3 - 0.1  # AUTO_CLEARANCE, within a cell
    planner = GlobalPlanner(OccupancyGrid.from_walls(walls, (0, 0, w, h), resolution=0.1, inflation=0.3))
    assert np.isfinite(planner.cost(picked.start, picked.goal))
    assert np.linalg.norm(picked.start - picked.goal) > min(w, h) / 2  # far apart in a room
    again = finish_scenario(Scenario("room", walls, {"a": Waypoint("a", 1.0, 1.0, 1.0)}, {}, [], None, None,
                                     (0, 0, w, h), "room"), seed=seed)
    np.testing.assert_array_equal(again.start, picked.start) and np.testing.assert_array_equal(again.goal, picked.goal)


def test_an_unreachable_goal_says_how_to_pick_another(tmp_path):
    # pedsim_ros's corridor.xml and singleagent.xml keep a robot_goal outside their walls; here one in a closed room
    room = "".join(f'<obstacle x1="{a}" y1="{b}" x2="{c}" y2="{d}"/>\n'
                   for a, b, c, d in [(20, 20, 26, 20), (26, 20, 26, 26), (26, 26, 20, 26), (20, 26, 20, 20)])
    path = write(tmp_path, BOX + room + '<waypoint id="robot_start" x="2" y="2" r="1"/>\n'
                 '<waypoint id="robot_goal" x="23" y="23" r="1"/>\n')
    with pytest.raises(ScenarioError, match=r"no collision-free path .* \(start from: file, goal from: file\); give "
                                            r"others with --start X Y / --goal X Y, or --start auto / --goal auto"):
        World(load_scenario(path)).reset(seed=0)
    world = World(load_scenario(path, goal="auto"))
    world.reset(seed=0)
    assert not (20 < world.scenario.goal[0] < 26 and 20 < world.scenario.goal[1] < 26)
