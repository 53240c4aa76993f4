from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ScenarioError
from crowdfm.paths import WORLDS_DIR, shared_subdir
from crowdfm.sim.scenario import (
    ALIASES,
    list_worlds,
    load_scenario,
    parse_scenario_file,
    rescale_counts,
    worlds_command,
)

SHARED = shared_subdir("scenarios")
needs_shared = pytest.mark.skipif(SHARED is None, reason="shared PEDSIM scenarios not present")

# README table: file -> (pedestrians, start, goal)
PAPER = {
    "cumberland_25": (25, (3, 7), (27, 23)),
    "cumberland_35": (35, (3, 7), (27, 23)),
    "cumberland": (28, (3, 7), (27, 23)),
    # the Lobby files say goal (26, 23), outside their own outline: the loader corrects it to (24, 19)
    **{f"eng_hall_{n}": (int(n.split("_")[0]), (1, 1), (24, 19)) for n in ("5", "15", "25", "35_new", "45", "55_new")},
    "freiburg_25": (25, (15, 5), (14, 24)),
    "freiburg_35": (35, (15, 5), (14, 24)),
    "social_contexts": (30, (4, 4), (22, 27)),
}

BOX = '<obstacle x1="0" y1="0" x2="30" y2="0"/><obstacle x1="30" y1="0" x2="30" y2="30"/>' \
      '<obstacle x1="30" y1="30" x2="0" y2="30"/><obstacle x1="0" y1="30" x2="0" y2="0"/>'


def write(tmp_path: Path, body: str, name: str = "world.xml") -> Path:
    p = tmp_path / name
    p.write_text(f'<?xml version="1.0"?>\n<scenario>\n{body}\n</scenario>\n')
    return p


def test_shipped_worlds():
    plaza = load_scenario("plaza")
    assert plaza.num_pedestrians == 30 and plaza.source == str(WORLDS_DIR / "plaza.xml")
    assert len(plaza.walls) >= 20 and plaza.bounds == (0.0, 0.0, 20.0, 20.0)
    np.testing.assert_array_equal(plaza.start, [1.5, 10]) and np.testing.assert_array_equal(plaza.goal, [18.5, 10])
    assert ("queue", "kiosk") in plaza.agents[-1].route and plaza.queues["kiosk"].direction == 90
    assert all(c.type != 2 for c in plaza.agents)  # the robot's cluster is dropped
    corridor = load_scenario("corridor")
    assert corridor.num_pedestrians == 10 and {c.route[0][1] for c in corridor.agents} == {"east_end", "west_end"}


@needs_shared
@pytest.mark.parametrize("stem", sorted(PAPER))
def test_shared_files_parse(stem):
    count, start, goal = PAPER[stem]
    s = load_scenario(SHARED / f"{stem}.xml")
    assert s.num_pedestrians == count
    np.testing.assert_array_equal(s.start, start)
    np.testing.assert_array_equal(s.goal, goal)
    assert s.walls.shape[1] == 4 and np.all(np.isfinite(s.walls))
    for c in s.agents:
        for kind, ref in c.route:
            assert ref in (s.waypoints if kind == "waypoint" else s.queues)


@needs_shared
def test_aliases_and_queue_named_by_addwaypoint():
    for alias, stem in ALIASES.items():
        assert load_scenario(alias).source.endswith(f"{stem}.xml")
    freiburg = load_scenario("freiburg_35")
    assert [("queue", "northwest_room")] in [c.route for c in freiburg.agents]
    assert load_scenario("cumberland_35", agents=45).num_pedestrians == 45


def test_missing_radius_takes_default_and_direction_is_ignored(tmp_path):
    s = parse_scenario_file(write(tmp_path, BOX + '<waypoint id="a" x="1" y="2" direction="0"/>'))
    assert s.waypoints["a"].r == 1.0


@pytest.mark.parametrize(
    "body, match",
    [
        ('<obstacle x1="0" y1="0" x2="1" y2="1">', r"world\.xml:\d+: malformed XML"),
        ('<agent x="1" y="1" n="1" dx="0" dy="0" type="0"><obstacle x1="0" y1="0" x2="1" y2="1"/></agent>',
         r"world\.xml:3: <obstacle> is not allowed inside <agent>"),
        ('<obstacle x1="0" y1="0" x2="1"/>', r"<obstacle> is missing attribute 'y2'"),
        ('<waypoint id="a" x="one" y="0" r="1"/>', r"<waypoint id='a'> attribute x='one' is not a number"),
        ('<waypoint id="a" x="nan" y="0" r="1"/>', r"attribute x='nan' must be finite"),
        ('<agent x="1" y="1" n="2.5" dx="0" dy="0" type="0"/>', r"n='2.5' must be an integer"),
        ('<agent x="1" y="1" n="2" dx="0" dy="0" type="7"/>', r"type=7 is unknown"),
        ('<agent x="1" y="1" n="2" dx="0" dy="0" type="0"><addwaypoint id="nowhere"/></agent>',
         r":3: <addwaypoint id='nowhere'> names no known id"),
        ('<waypoint id="a" x="1" y="1" r="1"/><queue id="a" x="1" y="1" direction="0"/>', "duplicate"),
        ('<addwaypoint id="a"/>', r"<addwaypoint> is not allowed inside <scenario>"),
    ],
)
def test_bad_files(tmp_path, body, match):
    path = write(tmp_path, body)
    with pytest.raises(ScenarioError, match=match) as err:
        parse_scenario_file(path)
    assert str(path) in str(err.value)


def test_unknown_world_lists_known(tmp_path):
    with pytest.raises(ScenarioError, match=r"unknown world 'atlantis'.*plaza"):
        load_scenario("atlantis", scenario_dir=tmp_path)
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "missing.xml")


def test_start_goal_validation(tmp_path):
    path = write(tmp_path, BOX + '<obstacle x1="10" y1="5" x2="10" y2="25"/>')
    s = load_scenario(path)  # no robot start or goal anywhere: both picked (tests/sim/test_pedsim_elements.py)
    assert (s.start_from, s.goal_from) == ("auto", "auto")
    s = load_scenario(path, start=(2, 2), goal=(28, 28))
    assert (s.start_from, s.goal_from) == ("given", "given")
    np.testing.assert_array_equal(s.goal, [28, 28])
    with pytest.raises(ScenarioError, match=r"start \(10.1, 12\) is 0.10 m from wall 4"):
        load_scenario(path, start=(10.1, 12), goal=(28, 28))
    with pytest.raises(ScenarioError, match=r"goal \(50, 3\) is off the map"):
        load_scenario(path, start=(2, 2), goal=(50, 3))
    with pytest.raises(ScenarioError, match=r"start must be finite, got \(nan, 2.0\)"):
        load_scenario(path, start=(float("nan"), 2), goal=(28, 28))
    with pytest.raises(ScenarioError, match="start must be two numbers"):
        load_scenario(path, start=(1, 2, 3), goal=(28, 28))


def test_paper_default_start_goal(tmp_path):
    path = write(tmp_path, BOX, name="cumberland_custom.xml")
    s = load_scenario(path)
    np.testing.assert_array_equal(s.start, [3, 7]) and np.testing.assert_array_equal(s.goal, [27, 23])


def test_search_path_order(tmp_path, monkeypatch):
    write(tmp_path, BOX + '<waypoint id="robot_start" x="2" y="2" r="1"/><waypoint id="robot_goal" x="5" y="5" r="1"/>',
          name="mine.xml")
    assert "mine" in list_worlds(tmp_path) and "plaza" in list_worlds(tmp_path)
    monkeypatch.setenv("CROWDFM_SCENARIO_PATH", str(tmp_path))
    assert list_worlds()["mine"] == tmp_path / "mine.xml"
    assert load_scenario("mine").name == "mine"
    # a same-named file earlier on the path wins over the package's own
    write(tmp_path, BOX + '<waypoint id="robot_start" x="2" y="2" r="1"/><waypoint id="robot_goal" x="5" y="5" r="1"/>',
          name="corridor.xml")
    assert load_scenario("corridor").source == str(tmp_path / "corridor.xml")


def test_worlds_command(capsys, tmp_path):
    assert worlds_command(str(tmp_path)) == 0
    out = capsys.readouterr().out
    assert "plaza" in out and " 30 " in out and "corridor" in out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 60), min_size=1, max_size=8), st.integers(0, 300))
def test_rescale_counts_exact_and_proportional(counts, total):
    if sum(counts) == 0:
        if total:
            with pytest.raises(ScenarioError, match="no pedestrian"):
                rescale_counts(counts, total)
        return
    new = rescale_counts(counts, total)
    assert sum(new) == total and all(n >= 0 for n in new)
    exact = np.asarray(counts) * total / sum(counts)
    assert np.all(np.abs(np.asarray(new) - exact) < 1)


def test_rescale_rejects_negative_and_non_integer():
    with pytest.raises(ScenarioError, match="agents must be >= 0, got -1"):
        rescale_counts([1, 2], -1)
    with pytest.raises(ScenarioError, match="agents must be an integer"):
        load_scenario("plaza", agents=2.5)


@needs_shared
def test_lobby_goal_is_corrected_inside_the_hall_and_reachable():
    from crowdfm.sim.world import World

    s = load_scenario("lobby_35")
    np.testing.assert_array_equal(s.goal, [24.0, 19.0])
    world = World(s)
    world.reset(seed=0)  # raises ScenarioError if the global planner finds no path
    assert np.linalg.norm(world.global_path[-1] - s.goal) < 1e-6
    # a caller's explicit goal is never corrected
    np.testing.assert_array_equal(load_scenario("lobby_35", goal=(20.0, 15.0)).goal, [20.0, 15.0])
