import xml.etree.ElementTree as ET

import numpy as np
import pytest
from references import grid_dijkstra
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError, ScenarioError
from crowdfm.paths import shared_subdir
from crowdfm.sim.global_path import GlobalPlanner, GlobalPlannerConfig, OccupancyGrid, subgoal_on_path

WALL_WITH_GAP = np.array([[5, 0, 5, 4], [5, 6, 5, 10]], float)  # x = 5, open for 4 < y < 6
BOX = (0.0, 0.0, 10.0, 10.0)


def length(path):
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def min_wall_distance(path, walls, step=0.02):
    """Smallest distance from the densely resampled polyline `path` to any wall segment."""
    pts = np.concatenate([np.linspace(a, b, max(2, int(np.linalg.norm(b - a) / step)))
                          for a, b in zip(path[:-1], path[1:])])  # (n, 2)
    p1, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    t = np.clip(np.einsum("pwi,wi->pw", pts[:, None] - p1, e) / np.einsum("wi,wi->w", e, e), 0, 1)
    return float(np.linalg.norm(pts[:, None] - (p1 + t[..., None] * e), axis=2).min())


def reference_cost(free, cost, res, start, goal):
    """Plain heapq Dijkstra on the 8-connected grid (no corner cutting), edge = length x mean cell cost."""
    return grid_dijkstra(free, cost, res, goal, start)


def test_grid_rasterises_and_inflates_walls():
    grid = OccupancyGrid.from_walls([[1.0, 0.0, 1.0, 2.0]], (0, 0, 2, 2), resolution=0.1, inflation=0.25)
    assert grid.shape == (20, 20)
    x = grid.centre_of(np.stack([np.arange(20), np.zeros(20, int)], axis=1))[:, 0]  # cell-centre x of column ix
    # wall cells are ix = 10 (x in [1.0, 1.1)); distance to their centres (1.05) <= 0.25 is occupied
    np.testing.assert_array_equal(grid.occupied[:, 5], np.abs(x - 1.05) <= 0.25 + 1e-12)
    np.testing.assert_allclose(grid.distance[:, 7], np.abs(x - 1.05), atol=1e-12)
    np.testing.assert_array_equal(grid.cell_of([[0.05, 1.99], [-3.0, 9.0]]), [[0, 19], [0, 19]])  # clipped
    empty = OccupancyGrid.from_walls(np.zeros((0, 4)), BOX)
    assert not empty.occupied.any() and np.isinf(empty.distance).all()


def test_straight_corridor_gives_straight_path():
    corridor = np.array([[0, 1, 10, 1], [0, 3, 10, 3]], float)  # y in (1, 3)
    planner = GlobalPlanner(OccupancyGrid.from_walls(corridor, (0, 0, 10, 4), inflation=0.3))
    path = planner.plan([1.0, 2.0], [9.0, 2.0])
    np.testing.assert_array_equal(path[0], [1.0, 2.0])
    np.testing.assert_array_equal(path[-1], [9.0, 2.0])
    assert length(path) == pytest.approx(8.0, abs=0.15)
    np.testing.assert_allclose(path[:, 1], 2.0, atol=0.06)  # stays on the centre line
    assert np.all(np.linalg.norm(np.diff(path, axis=0), axis=1) <= 0.1 + 1e-9)  # resampled densely


def test_path_goes_through_the_gap_with_clearance():
    planner = GlobalPlanner(OccupancyGrid.from_walls(WALL_WITH_GAP, BOX, inflation=0.3))
    path = planner.plan([1.0, 1.0], [9.0, 1.0])
    crossing = np.flatnonzero(np.diff(np.sign(path[:, 0] - 5.0)))[0]
    assert 4.3 < path[crossing, 1] < 5.7
    assert min_wall_distance(path, WALL_WITH_GAP) > 0.3
    # the soft cost keeps it farther from the wall ends than the plain shortest path does
    plain = GlobalPlanner(planner.grid, GlobalPlannerConfig(margin_cost=0.0)).plan([1.0, 1.0], [9.0, 1.0])
    assert min_wall_distance(path, WALL_WITH_GAP) > min_wall_distance(plain, WALL_WITH_GAP) + 0.1
    assert length(plain) < length(path) < 1.1 * length(plain)
    assert length(plain) < 2 * np.hypot(4, 4) + 0.3  # close to the Euclidean shortest path round the gap


def test_unreachable_goal_raises_naming_start_and_goal():
    closed = np.array([[5, 0, 5, 10]], float)
    planner = GlobalPlanner(OccupancyGrid.from_walls(closed, BOX))
    with pytest.raises(ScenarioError, match=r"start \[1.0, 1.0\].*goal \[9.0, 1.0\]"):
        planner.plan([1.0, 1.0], [9.0, 1.0])
    assert planner.cost([1.0, 1.0], [9.0, 1.0]) == np.inf


def test_start_and_goal_in_inflated_cells_are_snapped():
    planner = GlobalPlanner(OccupancyGrid.from_walls(WALL_WITH_GAP, BOX, inflation=0.3))
    start, goal = np.array([4.85, 2.0]), np.array([5.2, 8.0])  # right next to the wall, on either side
    path = planner.plan(start, goal)
    np.testing.assert_array_equal(path[[0, -1]], [start, goal])
    cells = planner.grid_path(start, goal)
    assert not planner.grid.occupied[cells[:, 0], cells[:, 1]].any()
    # the snapped cells are the nearest free ones, just outside the inflation radius
    assert np.linalg.norm(planner.grid.centre_of(cells[0]) - start) < 0.3
    assert np.linalg.norm(planner.grid.centre_of(cells[-1]) - goal) < 0.3
    crossings = np.flatnonzero(np.diff(np.sign(path[:, 0] - 5.0)))  # where the path crosses the wall's line
    assert len(crossings) >= 1 and np.all((path[crossings, 1] > 4.3) & (path[crossings, 1] < 5.7))


@pytest.mark.parametrize("seed", range(4))
def test_cost_matches_reference_dijkstra_on_small_grids(seed):
    rng = np.random.default_rng(seed)
    start = rng.uniform(0.1, 2.9, (6, 2))
    walls = np.concatenate([start, start + rng.uniform(-1, 1, (6, 2))], axis=1)
    grid = OccupancyGrid.from_walls(walls, (0, 0, 3, 3), resolution=0.2, inflation=0.2)
    planner = GlobalPlanner(grid, GlobalPlannerConfig(margin=0.6, margin_cost=1.5))
    free = ~grid.occupied
    cells = np.argwhere(free)
    for a, b in rng.choice(len(cells), (5, 2)):
        s, g = grid.centre_of(cells[a]), grid.centre_of(cells[b])
        expected = reference_cost(free, planner.cell_cost, grid.resolution, tuple(cells[a]), tuple(cells[b]))
        assert planner.cost(s, g) == pytest.approx(expected, rel=1e-12, abs=1e-12)
        if np.isfinite(expected):
            path = planner.grid_path(s, g)
            steps = np.abs(np.diff(path, axis=0))
            assert np.all(steps.max(axis=1) == 1)  # 8-connected moves
            c = planner.cell_cost[path[:, 0], path[:, 1]]
            walked = np.sum(np.hypot(*steps.T) * grid.resolution * (c[:-1] + c[1:]) / 2)
            assert walked == pytest.approx(expected, rel=1e-9)


def test_uniform_cost_is_bfs_distance_on_open_grid():
    # no walls, no soft cost: the cost is the octile distance between the cells
    grid = OccupancyGrid.from_walls(np.zeros((0, 4)), (0, 0, 2, 2), resolution=0.1)
    planner = GlobalPlanner(grid, GlobalPlannerConfig(margin_cost=0.0))
    s, g = np.array([0.05, 0.05]), np.array([1.55, 0.75])  # cells (0, 0) -> (15, 7)
    assert planner.cost(s, g) == pytest.approx(0.1 * (7 * np.sqrt(2) + 8))
    np.testing.assert_allclose(planner.plan(s, g), np.linspace(s, g, len(planner.plan(s, g))), atol=1e-9)


def test_cost_to_go_field_is_cached_per_goal():
    planner = GlobalPlanner(OccupancyGrid.from_walls(WALL_WITH_GAP, BOX), GlobalPlannerConfig(cache_size=2))
    planner.plan([1, 1], [9, 1])
    field = planner._fields[planner._snap(np.array([9.0, 1.0]))]
    planner.plan([2, 8], [9, 1])  # replanning from elsewhere to the same goal reuses the field
    assert len(planner._fields) == 1 and planner._fields[planner._snap(np.array([9.0, 1.0]))] is field
    planner.plan([1, 1], [9, 9])
    planner.plan([1, 1], [8, 8])
    assert len(planner._fields) == 2  # the oldest goal was dropped


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_shortcut_path_is_shorter_and_collision_free(seed):
    rng = np.random.default_rng(seed)
    start = rng.uniform(1, 9, (5, 2))
    walls = np.concatenate([start, start + rng.uniform(-3, 3, (5, 2))], axis=1)
    grid = OccupancyGrid.from_walls(walls, BOX, inflation=0.3)
    free = np.argwhere(~grid.occupied)
    s, g = grid.centre_of(free[rng.choice(len(free), 2, replace=False)])
    smooth = GlobalPlanner(grid)
    raw = GlobalPlanner(grid, GlobalPlannerConfig(shortcut=False))
    try:
        path = smooth.plan(s, g)
    except ScenarioError:
        return
    raw_path = raw.plan(s, g)
    assert length(path) <= length(raw_path) + 1e-9
    cells = grid.cell_of(path)
    assert not grid.occupied[cells[:, 0], cells[:, 1]].any()
    assert np.all(np.linalg.norm(np.diff(path, axis=0), axis=1) <= grid.resolution + 1e-9)


def test_scenario_world_path_if_data_present():
    scenarios = shared_subdir("scenarios")
    if scenarios is None:
        pytest.skip("shared scenario data not present")
    root = ET.parse(scenarios / "cumberland_35.xml").getroot()
    walls = np.array([[float(o.get(k)) for k in ("x1", "y1", "x2", "y2")] for o in root.iter("obstacle")])
    bounds = (*walls.reshape(-1, 2).min(axis=0) - 1, *walls.reshape(-1, 2).max(axis=0) + 1)
    planner = GlobalPlanner(OccupancyGrid.from_walls(walls, bounds))
    path = planner.plan([3.0, 7.0], [27.0, 23.0])  # DRL-VO's start -> goal for Cumberland
    assert min_wall_distance(path, walls) > 0.3
    assert np.hypot(24, 16) < length(path) < 1.5 * np.hypot(24, 16)


# subgoal ------------------------------------------------------------------------------------------------
def test_subgoal_distances_along_path():
    path = np.array([[0, 0], [4, 0], [4, 4]], float)  # an L of length 8
    np.testing.assert_allclose(subgoal_on_path(path, [0, 0], 3.0), [3, 0])
    np.testing.assert_allclose(subgoal_on_path(path, [3, 0.5], 3.0), [4, 2])  # projected to (3, 0), round the corner
    np.testing.assert_allclose(subgoal_on_path(path, [1, -2], 0.0), [1, 0])
    np.testing.assert_allclose(subgoal_on_path(path, [4, 3], 3.0), [4, 4])  # goal nearer than the lookahead
    np.testing.assert_allclose(subgoal_on_path(path[:1], [5, 5], 3.0), [0, 0])
    with pytest.raises(CrowdFMError, match="path"):
        subgoal_on_path(np.zeros((0, 2)), [0, 0])
    with pytest.raises(ConfigError, match="lookahead"):
        subgoal_on_path(path, [0, 0], -1.0)


def point_at(path, arc, s):
    return np.array([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), lookahead=st.floats(0.0, 20.0), frac=st.floats(0.0, 1.0))
def test_subgoal_is_lookahead_along_path_property(seed, lookahead, frac):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 15))
    # x strictly increasing: the polyline never comes back, so each of its points is its own closest point
    path = np.stack([np.cumsum(rng.uniform(0.1, 1, n)), np.cumsum(rng.uniform(-1, 1, n))], axis=1)  # (L, 2)
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s0 = frac * arc[-1]
    sub = subgoal_on_path(path, point_at(path, arc, s0), lookahead)
    expected = path[-1] if s0 + lookahead >= arc[-1] else point_at(path, arc, s0 + lookahead)
    np.testing.assert_allclose(sub, expected, atol=1e-9)


def test_bad_grid_and_planner_inputs():
    with pytest.raises(ScenarioError, match="bounds"):
        OccupancyGrid.from_walls(WALL_WITH_GAP, (0, 0, -1, 5))
    with pytest.raises(ScenarioError, match="walls"):
        OccupancyGrid.from_walls([[0, 0, 1]], BOX)
    with pytest.raises(ConfigError, match="resolution"):
        OccupancyGrid.from_walls(WALL_WITH_GAP, BOX, resolution=0.0)
    with pytest.raises(ConfigError, match="inflation"):
        OccupancyGrid.from_walls(WALL_WITH_GAP, BOX, inflation=-0.1)
    with pytest.raises(ConfigError, match="margin_cost"):
        GlobalPlannerConfig(margin_cost=-1.0)
    with pytest.raises(ConfigError, match="shortcut_window"):
        GlobalPlannerConfig(shortcut_window=0)
    planner = GlobalPlanner(OccupancyGrid.from_walls(WALL_WITH_GAP, BOX))
    with pytest.raises(CrowdFMError, match="start"):
        planner.plan([1, 1, 1], [9, 1])
    with pytest.raises(CrowdFMError, match="goal"):
        planner.plan([1, 1], [np.nan, 1])
    with pytest.raises(ScenarioError, match="no free cell"):
        GlobalPlanner(OccupancyGrid.from_walls([[4, 5, 6, 5]], (4.8, 4.8, 5.2, 5.2), inflation=1.0))
