import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from crowdfm.errors import ScenarioError
from crowdfm.paths import shared_subdir
from crowdfm.sim.barn import CELL, MARGIN, barn_scenario, grid_outline, load_barn_grid
from crowdfm.sim.crowd import Crowd, segments_cross
from crowdfm.sim.procedural import CLEARANCE, GRID, KINDS, free_space, procedural_scenario
from crowdfm.sim.scenario import nearest_walls

needs_barn = pytest.mark.skipif(shared_subdir("barn") is None, reason="shared BARN layouts not present")


def boundary_edges(grid: np.ndarray) -> set:
    """Reference: unit boundary edges of the occupied cells, by a plain loop over cells and their 4 sides."""
    edges = set()
    rows, cols = grid.shape
    occ = lambda r, c: 0 <= r < rows and 0 <= c < cols and grid[r, c]  # noqa: E731
    for r in range(rows):
        for c in range(cols):
            if not grid[r, c]:
                continue
            if not occ(r - 1, c):
                edges.add(((c, r), (c + 1, r)))
            if not occ(r + 1, c):
                edges.add(((c, r + 1), (c + 1, r + 1)))
            if not occ(r, c - 1):
                edges.add(((c, r), (c, r + 1)))
            if not occ(r, c + 1):
                edges.add(((c + 1, r), (c + 1, r + 1)))
    return edges


def unit_edges(segments: np.ndarray) -> list:
    out = []
    for x1, y1, x2, y2 in np.rint(segments).astype(int):
        if y1 == y2:
            out += [((x, y1), (x + 1, y1)) for x in range(min(x1, x2), max(x1, x2))]
        else:
            out += [((x1, y), (x1, y + 1)) for y in range(min(y1, y2), max(y1, y2))]
    return out


@settings(max_examples=150, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 7), st.integers(1, 7))))
def test_outline_covers_exactly_the_boundary_with_merged_runs(grid):
    segments = grid_outline(grid, cell=1.0)
    edges = unit_edges(segments)
    assert len(edges) == len(set(edges))  # no edge twice
    assert set(edges) == boundary_edges(grid)
    # merged: no two segments on one line share an end point
    ends = {}
    for x1, y1, x2, y2 in segments:
        horizontal = y1 == y2
        for pt in ((x1, y1), (x2, y2)):
            key = (horizontal, pt)
            assert key not in ends, f"unmerged run at {pt}"
            ends[key] = True


def test_outline_scales_with_cell():
    seg = grid_outline(np.array([[True, True]]), cell=0.15)
    assert len(seg) == 4
    np.testing.assert_allclose(sorted(np.abs(seg[:, 2] - seg[:, 0]) + np.abs(seg[:, 3] - seg[:, 1])),
                               [0.15, 0.15, 0.3, 0.3])


@needs_barn
def test_barn_scenario():
    grid = load_barn_grid(0)
    assert grid.shape == (30, 30) and grid[0].all() and grid[-1].all()  # BARN's side walls are rows 0, 29
    s = barn_scenario(0, agents=8, seed=2)
    assert s.num_pedestrians == 8 and s.name == "barn_0"
    assert 10 < len(s.walls) < 400
    assert s.bounds == (-MARGIN, 0.0, 30 * CELL + MARGIN, 30 * CELL)
    assert s.start[0] < 0 < 30 * CELL < s.goal[0]  # at the open ends, before and after the field
    t = barn_scenario(0, agents=8, seed=2)
    assert [(c.x, c.y) for c in s.agents] == [(c.x, c.y) for c in t.agents]
    assert [(c.x, c.y) for c in barn_scenario(0, agents=8, seed=3).agents] != [(c.x, c.y) for c in s.agents]
    crowd = Crowd(s, np.random.default_rng(0))
    for _ in range(200):
        before = crowd.positions.copy()
        crowd.step(0.025)
        assert not segments_cross(before, crowd.positions, s.walls).any()
    with pytest.raises(ScenarioError, match=r"BARN index must be an integer in \[0, 299\], got 300"):
        barn_scenario(300)


def test_barn_without_shared_data(tmp_path, monkeypatch):
    monkeypatch.setenv("CROWDFM_DATA", str(tmp_path))  # a data folder without barn/
    with pytest.raises(ScenarioError, match="BARN layouts are not available"):
        barn_scenario(0)
    (tmp_path / "barn").mkdir()
    with pytest.raises(ScenarioError, match=r"looked for .*barn_cylinder_grids\.npz"):
        barn_scenario(0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_procedural_worlds(kind, seed):
    s = procedural_scenario(seed, agents=15, kind=kind)
    again = procedural_scenario(seed, agents=15, kind=kind)
    np.testing.assert_array_equal(s.walls, again.walls)
    np.testing.assert_array_equal(s.start, again.start)
    assert s.num_pedestrians == 15
    # start and goal are free and joined by a free path on the coarse grid
    xmin, ymin, xmax, ymax = s.bounds
    centres, labels = free_space(s.walls, xmax, ymax)
    cell = lambda p: labels[int(p[1] // GRID), int(p[0] // GRID)]  # noqa: E731
    assert cell(s.start) > 0 and cell(s.start) == cell(s.goal)
    assert nearest_walls(np.stack([s.start, s.goal]), s.walls)[2].min() >= CLEARANCE - 1e-9
    assert np.linalg.norm(s.goal - s.start) > 0.4 * min(xmax - xmin, ymax - ymin)
    for c in s.agents:
        assert all(ref in s.waypoints for _, ref in c.route)


def test_procedural_any_and_errors():
    assert procedural_scenario(6, 5).name == f"procedural_{KINDS[6 % 4]}_6"
    assert not np.array_equal(procedural_scenario(1, 5, "open").walls, procedural_scenario(2, 5, "open").walls)
    with pytest.raises(ScenarioError, match="unknown procedural kind 'maze'"):
        procedural_scenario(0, 5, "maze")
    with pytest.raises(ScenarioError, match="agents must be a non-negative integer, got -2"):
        procedural_scenario(0, -2)
