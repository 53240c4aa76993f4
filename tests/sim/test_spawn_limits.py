"""Spawning only on the walkable area, saying what could not be placed, and refusing worlds too big to run."""

import time
import warnings

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, ScenarioError
from crowdfm.paths import shared_subdir
from crowdfm.sim import global_path
from crowdfm.sim.crowd import SPAWN_ATTEMPTS, SPAWN_GROW_EVERY, Crowd, CrowdConfig, WalkableArea, segments_cross
from crowdfm.sim.global_path import OccupancyGrid
from crowdfm.sim.procedural import procedural_scenario
from crowdfm.sim.scenario import (
    MAX_AGENTS,
    MAX_CLUSTERS,
    MAX_ROUTE,
    MAX_WALLS,
    MAX_WAYPOINTS,
    AgentCluster,
    Scenario,
    Waypoint,
    list_worlds,
    load_scenario,
    nearest_walls,
    parse_scenario_file,
)
from crowdfm.sim.world import World

CFG = CrowdConfig()
BOX = "".join(f'<obstacle x1="{a}" y1="{b}" x2="{c}" y2="{d}"/>\n'
              for a, b, c, d in [(0, 0, 20, 0), (20, 0, 20, 20), (20, 20, 0, 20), (0, 20, 0, 0)])
PILLAR = "".join(f'<obstacle x1="{a}" y1="{b}" x2="{c}" y2="{d}"/>\n'
                 for a, b, c, d in [(8, 8, 11, 8), (11, 8, 11, 11), (11, 11, 8, 11), (8, 11, 8, 8)])
WAYPOINTS = ('<waypoint id="robot_start" x="2" y="2" r="1"/>\n<waypoint id="robot_goal" x="18" y="18" r="1"/>\n'
             '<waypoint id="a" x="15" y="4" r="1"/>\n')


def agent(x, y, n, d=1.0):
    return f'<agent x="{x}" y="{y}" n="{n}" dx="{d}" dy="{d}" type="0"><addwaypoint id="a"/></agent>\n'


def write(tmp_path, body, name="world.xml"):
    path = tmp_path / name
    path.write_text(f'<?xml version="1.0"?>\n<scenario>\n{body}</scenario>\n')
    return path


def crowd_of(tmp_path, body, seed=0):
    return Crowd(load_scenario(write(tmp_path, body)), np.random.default_rng(seed))


def one_line(err) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    return msg


# ------------------------------------------------------------------------------------------ misplaced clusters
def test_cluster_inside_a_pillar_is_refused_naming_it(tmp_path):
    with pytest.raises(ScenarioError) as err:
        crowd_of(tmp_path, BOX + PILLAR + WAYPOINTS + agent(9.5, 9.5, 8, 2.0))
    msg = one_line(err)
    assert "world.xml:14: <agent> cluster 0 at (9.5, 9.5) with n=8" in msg and "walkable area" in msg


def test_cluster_outside_the_building_is_refused(tmp_path):
    body = BOX + WAYPOINTS + agent(5, 5, 3) + agent(-30, -30, 8, 2.0)
    with pytest.raises(ScenarioError, match=r"world\.xml:\d+: <agent> cluster 1 at \(-30, -30\) with n=8"):
        crowd_of(tmp_path, body)
    # just outside the outer wall, still inside the bounds' margin: outside as well
    with pytest.raises(ScenarioError, match=r"cluster 1 at \(20.5, 10\)"):
        crowd_of(tmp_path, BOX + WAYPOINTS + agent(5, 5, 3) + agent(20.5, 10, 2, 0.2))


def test_closed_room_is_outside_and_a_door_lets_it_in(tmp_path):
    room = [(12, 12, 16, 12), (16, 12, 16, 16), (16, 16, 12, 16)]
    walls = "".join(f'<obstacle x1="{a}" y1="{b}" x2="{c}" y2="{d}"/>\n' for a, b, c, d in room)
    closed = walls + '<obstacle x1="12" y1="16" x2="12" y2="12"/>\n'
    door = walls + '<obstacle x1="12" y1="16" x2="12" y2="15"/>\n<obstacle x1="12" y1="13" x2="12" y2="12"/>\n'
    with pytest.raises(ScenarioError, match="cluster 0 at"):
        crowd_of(tmp_path, BOX + closed + WAYPOINTS + agent(14, 14, 4))
    crowd = crowd_of(tmp_path, BOX + door + WAYPOINTS + agent(14, 14, 4))
    assert crowd.valid.all() and np.all(np.abs(crowd.positions - 14) < 2)


def test_crowded_cluster_places_what_fits_and_says_so(tmp_path):
    path = write(tmp_path, BOX + WAYPOINTS + agent(10, 10, 3) + agent(3, 17, 400, 1.0))
    with pytest.warns(RuntimeWarning, match=r"cluster 1 at \(3, 17\): placed \d+ of 400"):
        crowd = Crowd(load_scenario(path), np.random.default_rng(0))
    report = crowd.spawn_report
    assert report.requested == 403 == len(crowd.positions)
    assert report.spawned == int(crowd.valid.sum()) < 403
    assert report.clusters[0] == (3, 3) and report.clusters[1][0] == 400 and 0 < report.clusters[1][1] < 400
    assert len(report.warnings) == 1 and f"{path}:" in report.warnings[0] and "\n" not in report.warnings[0]
    assert report.as_dict()["spawned"] == report.spawned
    before = crowd.positions[~crowd.valid].copy()
    crowd.step(0.025)
    np.testing.assert_array_equal(crowd.positions[~crowd.valid], before)  # never simulated


def test_more_than_the_area_holds_is_refused_fast(tmp_path):
    path = write(tmp_path, BOX + WAYPOINTS + agent(10, 10, 3))
    start = time.monotonic()
    with pytest.raises(ScenarioError) as err:
        Crowd(load_scenario(path, agents=5000), np.random.default_rng(0))
    assert time.monotonic() - start < 30.0  # refused before the work: the old code ran for minutes
    assert "asks for 5000 pedestrians" in one_line(err) and "spawn_spacing 0.6 m" in str(err.value)


@pytest.mark.parametrize("name", sorted(list_worlds()))
def test_every_real_world_spawns_everyone(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        crowd = Crowd(load_scenario(name), np.random.default_rng(0))
    assert crowd.valid.all() and crowd.spawn_report.spawned == crowd.spawn_report.requested > 0
    assert crowd.spawn_report.warnings == ()


def test_procedural_worlds_spawn_everyone():
    for seed in range(8):
        crowd = Crowd(procedural_scenario(seed, agents=20), np.random.default_rng(seed))
        assert crowd.valid.all() and crowd.spawn_report.spawned == 20


def reference_spawn(crowd_scenario, rng, cfg=CFG):
    """One try at a time, as the spawn rule reads: (positions (P, 2), valid (P,))."""
    area = WalkableArea.of(crowd_scenario, crowd_scenario.walls)
    cluster = np.repeat(np.arange(len(crowd_scenario.agents)), [c.n for c in crowd_scenario.agents])
    positions, valid, full = np.zeros((len(cluster), 2)), np.zeros(len(cluster), dtype=bool), set()
    for p, ci in enumerate(cluster):
        if ci in full:
            continue
        c = crowd_scenario.agents[ci]
        centre, half = np.array([c.x, c.y]), np.array([c.dx, c.dy]) / 2
        for attempt in range(SPAWN_ATTEMPTS):
            cand = centre + rng.uniform(-1, 1, 2) * (half + cfg.spawn_spacing * (attempt // SPAWN_GROW_EVERY))
            if valid.any() and np.min(np.linalg.norm(positions[valid] - cand, axis=1)) < cfg.spawn_spacing:
                continue
            if nearest_walls(cand[None], crowd_scenario.walls)[2][0] <= cfg.radius:
                continue
            if segments_cross(centre[None], cand[None], crowd_scenario.walls)[0] or not area.contains(cand[None])[0]:
                continue
            positions[p], valid[p] = cand, True
            break
        else:
            full.add(ci)
    return positions, valid


@pytest.mark.parametrize("name, agents", [("plaza", None), ("corridor", 12), ("corridor", 60)])
def test_batched_spawn_matches_one_try_at_a_time(name, agents, monkeypatch):
    scenario = load_scenario(name, agents=agents)
    after_spawn = []
    make_groups = Crowd._make_groups
    monkeypatch.setattr(Crowd, "_make_groups",
                        lambda self: after_spawn.append(self.rng.bit_generator.state) or make_groups(self))
    rng_b = np.random.default_rng(5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        crowd = Crowd(scenario, np.random.default_rng(5))
    rng_b.normal(CFG.speed_mean, CFG.speed_std, len(crowd.positions))  # the desired speeds come first
    positions, valid = reference_spawn(scenario, rng_b)
    np.testing.assert_array_equal(crowd.valid, valid)
    np.testing.assert_array_equal(crowd.positions[valid], positions[valid])
    assert after_spawn == [rng_b.bit_generator.state]  # the generator is left where one-by-one tries leave it


def test_same_seed_same_crowd():
    a, b = (Crowd(load_scenario("plaza"), np.random.default_rng(3)) for _ in range(2))
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.groups, b.groups)


ROOM = 20.0


@settings(max_examples=40, deadline=None)
@given(
    pillars=st.lists(st.tuples(st.floats(3, 15), st.floats(3, 15), st.floats(0.3, 3), st.floats(0.3, 3)),
                     max_size=4),
    clusters=st.lists(st.tuples(st.floats(0.5, 19.5), st.floats(0.5, 19.5), st.integers(1, 12), st.floats(0, 4)),
                      min_size=1, max_size=3),
    seed=st.integers(0, 2**16),
)
def test_spawned_people_are_on_free_walkable_space(pillars, clusters, seed):
    s = ROOM
    walls = [[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]]
    for x, y, w, h in pillars:
        walls += [[x, y, x + w, y], [x + w, y, x + w, y + h], [x + w, y + h, x, y + h], [x, y + h, x, y]]
    walls = np.asarray(walls, dtype=float)
    agents = [AgentCluster(x, y, n, d, d, 0, [("waypoint", "a")]) for x, y, n, d in clusters]
    scenario = Scenario("prop", walls, {"a": Waypoint("a", 1.0, 19.0, 1.0)}, {}, agents,
                        np.array([1.0, 1.0]), np.array([19.0, 19.0]), (0.0, 0.0, s, s), "hypothesis")

    def inside_pillar(p):
        return any(x < p[0] < x + w and y < p[1] < y + h for x, y, w, h in pillars)

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            crowd = Crowd(scenario, np.random.default_rng(seed))
    except ScenarioError as e:
        assert "cluster" in str(e) and "\n" not in str(e)
        event("refused")
        return
    event("spawned")
    for c in agents:  # a cluster centre inside a pillar or outside the room is never accepted
        assert not inside_pillar((c.x, c.y)) and 0 < c.x < s and 0 < c.y < s
    pos = crowd.positions[crowd.valid]  # (V, 2)
    assert crowd.spawn_report.spawned == len(pos) and crowd.spawn_report.requested == sum(c.n for c in agents)
    if len(pos):
        assert np.all((pos > 0) & (pos < s))
        assert not any(inside_pillar(p) for p in pos)
        assert nearest_walls(pos, walls)[2].min() > CFG.radius >= CFG.body_radius
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 9
        assert d.min() >= CFG.spawn_spacing


# ------------------------------------------------------------------------------------------------ size limits
def test_huge_cluster_is_refused_fast(tmp_path):
    start = time.monotonic()
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, BOX + WAYPOINTS + agent(10, 10, 10**8)))
    assert time.monotonic() - start < 30.0  # refused before the work: the old code ran for minutes
    assert f"n=100000000 brings the pedestrians to 100000000, over the limit of {MAX_AGENTS}" in one_line(err)
    with pytest.raises(ScenarioError, match=f"agents=100000000 is over the limit of {MAX_AGENTS}"):
        load_scenario(write(tmp_path, BOX + WAYPOINTS + agent(10, 10, 3)), agents=10**8)
    scenario = load_scenario(write(tmp_path, BOX + WAYPOINTS + agent(10, 10, 3)))
    scenario.agents[0].n = 10**8  # built or changed in code: the crowd checks before allocating
    start = time.monotonic()
    with pytest.raises(ScenarioError, match=f"has 100000000 pedestrians, over the limit of {MAX_AGENTS}"):
        Crowd(scenario, np.random.default_rng(0))
    assert time.monotonic() - start < 30.0  # refused before the work: the old code ran for minutes


@pytest.mark.parametrize("end, match", [
    ("1e9", r"attribute x2='1e9' exceeds the limit \|x2\| <= 1e\+06"),
    ("1e5", r"spans 1e\+05 m x 20 m: a 0.1 m grid .* over the limit of 4000000"),
])
def test_huge_wall_is_refused_at_load(tmp_path, end, match):
    start = time.monotonic()
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(write(tmp_path, BOX + WAYPOINTS + f'<obstacle x1="0" y1="0" x2="{end}" y2="5"/>\n'))
    assert time.monotonic() - start < 2.0 and "world.xml" in one_line(err)


def test_huge_grid_is_refused_before_allocating():
    start = time.monotonic()
    with pytest.raises(ScenarioError, match="over the limit of 4000000 cells") as err:
        OccupancyGrid.from_walls([[0, 0, 1e9, 1e9]], (0, 0, 1e9, 1e9))
    one_line(err)
    with pytest.raises(ScenarioError, match="over the limit of 4000000 cells"):
        OccupancyGrid.from_walls([[0, 0, 1, 1]], (0, 0, 10, 10), resolution=1e-3)
    with pytest.raises(ScenarioError, match=f"over the limit of {MAX_WALLS}"):
        OccupancyGrid.from_walls(np.zeros((MAX_WALLS + 1, 4)), (0, 0, 10, 10))
    with pytest.raises(ScenarioError, match="samples at 0.1 m, over the limit"):
        OccupancyGrid.from_walls(np.tile([[0.0, 0.0, 190.0, 190.0]], (10_000, 1)), (0, 0, 190, 190))
    assert time.monotonic() - start < 30.0  # refused before the work: the old code ran for minutes
    scenario = load_scenario("corridor")  # a finer grid than the scenario check assumes: still refused, named
    with pytest.raises(ScenarioError, match=r"scenario corridor \(.*corridor.xml\): occupancy grid"):
        World(scenario, config=__import__("crowdfm.sim.world", fromlist=["WorldConfig"]).WorldConfig(
            grid_resolution=1e-3))


def test_chunked_rasterisation_is_unchanged(monkeypatch):
    walls = np.array([[0.3, 0.2, 9.7, 4.1], [1, 9, 1, 9], [5.05, 0, 5.05, 10], [9.9, 9.9, 0.1, 7.3]])
    whole = OccupancyGrid.from_walls(walls, (0, 0, 10, 10)).distance
    monkeypatch.setattr(global_path, "_SAMPLE_CHUNK", 7)
    np.testing.assert_array_equal(OccupancyGrid.from_walls(walls, (0, 0, 10, 10)).distance, whole)


def test_chunked_nearest_walls_is_unchanged():
    rng = np.random.default_rng(0)
    walls, points = rng.uniform(0, 10, (3000, 4)), rng.uniform(0, 10, (700, 2))  # > 2^20 pairs: two chunks
    k, closest, dist = nearest_walls(points, walls)
    for i in (0, 349, 350, 699):
        ki, ci, di = nearest_walls(points[i:i + 1], walls)
        assert k[i] == ki[0] and np.array_equal(closest[i], ci[0]) and dist[i] == di[0]


@pytest.mark.parametrize("element, limit, what", [
    ('<obstacle x1="1" y1="1" x2="2" y2="2"/>', MAX_WALLS, "wall segments"),
    ('<waypoint id="w{k}" x="1" y="1" r="1"/>', MAX_WAYPOINTS, "waypoints and queues"),
    ('<agent x="5" y="5" n="0" dx="1" dy="1" type="0"/>', MAX_CLUSTERS, "agent clusters"),
])
def test_too_many_elements_are_refused_at_the_first_one_over(tmp_path, element, limit, what):
    body = BOX + WAYPOINTS + "".join(element.format(k=k) + "\n" for k in range(limit + 1))
    start = time.monotonic()
    with pytest.raises(ScenarioError, match=f"more than {limit} {what} per scenario") as err:
        parse_scenario_file(write(tmp_path, body))
    assert time.monotonic() - start < 5.0 and "world.xml:" in one_line(err)


def test_too_long_route_is_refused(tmp_path):
    route = '<addwaypoint id="a"/>' * (MAX_ROUTE + 1)
    body = BOX + WAYPOINTS + f'<agent x="5" y="5" n="1" dx="1" dy="1" type="0">{route}</agent>\n'
    with pytest.raises(ScenarioError, match=f"more than {MAX_ROUTE} route entries in one cluster"):
        parse_scenario_file(write(tmp_path, body))
    body = BOX + WAYPOINTS + agent(5, 5, 1) * 3  # many short routes are fine
    assert len(parse_scenario_file(write(tmp_path, body)).agents) == 3


@pytest.mark.parametrize("agents", [float("inf"), "many", 2.5, True])
def test_bad_agent_counts_are_one_line_errors(tmp_path, agents):
    with pytest.raises(ScenarioError, match="agents must be an integer"):
        load_scenario(write(tmp_path, BOX + WAYPOINTS + agent(10, 10, 3)), agents=agents)


def test_spawn_spacing_has_a_floor():
    with pytest.raises(ConfigError, match="CrowdConfig.spawn_spacing must be >= 0.1"):
        CrowdConfig(spawn_spacing=0.01)


def test_barn_worlds_spawn_everyone_if_data_present():
    if shared_subdir("barn") is None:
        pytest.skip("BARN data not present")
    from crowdfm.sim.barn import barn_scenario

    for index in (0, 101, 299):
        crowd = Crowd(barn_scenario(index, agents=10, seed=index), np.random.default_rng(index))
        assert crowd.valid.all() and crowd.spawn_report.spawned == 10


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 5), max_size=30), st.integers(-1, 32))
def test_smallest_stable_is_the_head_of_a_stable_argsort(values, k):
    from crowdfm.sim.crowd import _smallest_stable

    values = np.asarray(values, dtype=float)  # small integers: many ties
    want = np.argsort(values, kind="stable")[:max(k, 0)]
    np.testing.assert_array_equal(np.sort(_smallest_stable(values, k)), np.sort(want))  # the same set
