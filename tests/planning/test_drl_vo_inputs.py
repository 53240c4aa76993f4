"""DRL-VO's observation builder against hand-made scenes and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.planning.drl_vo_inputs import (
    BEAM_ANGLES,
    OBS_SIZE,
    DrlVoInputs,
    assemble,
    central_scan,
    lidar_map,
    pedestrian_map,
    pure_pursuit_point,
    scan_rows,
)
from crowdfm.sensors import RawSensors
from crowdfm.sim.lidar import Lidar, LidarConfig

HOKUYO = {"angle_min": -3 * np.pi / 4, "angle_increment": np.pi / 720}
"""DRL-VO's scanner: 1080 beams over 270 degrees, 0.25 degrees apart"""


def sensors(ranges, people=(), path=((0.0, 0.0), (5.0, 0.0)), range_max=10.0, **angles) -> RawSensors:
    angles = angles or {"angle_min": -np.pi, "angle_increment": 2 * np.pi / len(ranges)}
    return RawSensors(ranges=np.asarray(ranges, float), range_max=range_max, people=np.asarray(people, float),
                      path=np.asarray(path, float), **angles)


# ------------------------------------------------------------------------------------------------ pedestrian map
def test_a_pedestrian_lands_in_its_cell_with_its_own_velocity():
    m = pedestrian_map(np.array([[3.1, -2.6, 0.7, -0.4]]))
    r, c = math.floor(3.1 / 0.25), math.floor((10 + 2.6) / 0.25)  # 12, 50
    assert m.shape == (2, 80, 80) and (r, c) == (12, 50)
    assert m[0, r, c] == pytest.approx(0.7) and m[1, r, c] == pytest.approx(-0.4)
    m[:, r, c] = 0
    assert not m.any()


def test_the_map_edges_and_what_falls_outside():
    m = pedestrian_map(np.array([[20.0, -10.0, 1.0, 1.0], [0.0, 10.0, 2.0, 2.0]]))
    assert m[0, 79, 79] == 1.0 and m[0, 0, 0] == 2.0  # x = 20 and y = -10 clamp to the last row / column
    assert not pedestrian_map(np.array([[-0.01, 0, 1, 1], [20.01, 0, 1, 1], [5, 10.01, 1, 1], [5, -10.5, 1, 1]])).any()
    assert not pedestrian_map(np.zeros((0, 4))).any()


def test_the_last_pedestrian_listed_wins_a_shared_cell():
    m = pedestrian_map(np.array([[1.01, 0.01, 1.0, 0.0], [1.1, 0.1, -1.0, 0.5]]))
    assert m[0, 4, 39] == -1.0 and m[1, 4, 39] == 0.5


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.lists(st.tuples(*[st.floats(-12, 22, allow_nan=False)] * 2, *[st.floats(-2, 2, allow_nan=False)] * 2),
                max_size=12))
def test_pedestrian_map_matches_a_per_cell_reference(people):
    people = np.array(people, float).reshape(-1, 4)
    m = pedestrian_map(people)
    want = np.zeros((2, 80, 80), np.float32)
    for x, y, vx, vy in people:
        if 0 <= x <= 20 and -10 <= y <= 10:
            want[:, min(int(x // 0.25), 79), min(int((10 - y) // 0.25), 79)] = vx, vy
    np.testing.assert_array_equal(m, want)


# ------------------------------------------------------------------------------------------------ LiDAR
def test_drl_vo_s_own_scanner_gives_its_central_beams_unchanged():
    ranges = np.linspace(0.5, 9.0, 1080)
    ranges[500] = 10.0  # no return
    ranges[600] = np.inf
    scan = central_scan(sensors(ranges, **HOKUYO))
    want = ranges[180:900].copy()
    want[[500 - 180, 600 - 180]] = 0.0  # DRL-VO's no-return -> 0
    np.testing.assert_allclose(scan, want, rtol=1e-6)


def test_a_full_circle_scan_is_resampled_by_the_nearest_beam():
    lidar = Lidar(LidarConfig())  # our default: 1080 beams over 360 degrees
    ranges = np.full(1080, 10.0)
    ranges[540] = 3.0  # the beam straight ahead (angle 0)
    scan = central_scan(RawSensors(ranges=ranges, angle_min=lidar.start, angle_increment=lidar.step, range_max=10.0,
                                   people=np.zeros((0, 4)), path=np.zeros((1, 2))))
    hit = np.nonzero(scan)[0]
    assert set(scan[hit]) == {3.0}
    assert np.all(np.abs(BEAM_ANGLES[hit]) <= lidar.step / 2 + 1e-12)  # the DRL-VO beams nearest to angle 0
    assert len(hit) == 2 or len(hit) == 1


def test_a_wall_ahead_reads_its_closed_form_distance():
    lidar = Lidar(LidarConfig())
    ranges = lidar.scan((0.0, 0.0, 0.0), np.array([[2.0, -50.0, 2.0, 50.0]]), np.zeros((0, 2)), np.zeros(0))
    scan = central_scan(RawSensors(ranges=ranges, angle_min=lidar.start, angle_increment=lidar.step, range_max=10.0,
                                   people=np.zeros((0, 4)), path=np.zeros((1, 2))))
    source = np.round((BEAM_ANGLES - lidar.start) / lidar.step) * lidar.step + lidar.start  # angle of the beam read
    cos = np.cos(source)
    want = np.where(cos > 0.2, 2.0 / np.maximum(cos, 0.2), 0.0)  # beyond 10 m (cos < 0.2): no return, 0
    np.testing.assert_allclose(scan, want, rtol=1e-5)


def test_scan_rows_are_each_bin_s_min_and_mean():
    scan = np.arange(720, dtype=np.float32)
    rows = scan_rows(scan)
    np.testing.assert_allclose(rows[0], 9 * np.arange(80))
    np.testing.assert_allclose(rows[1], 9 * np.arange(80) + 4)
    scan[9:18] = [0.0, 3, 3, 3, 3, 3, 3, 3, 5]  # bin 1: a no-return beam counts as 0 in min and mean
    rows = scan_rows(scan)
    assert rows[0, 1] == 0.0 and rows[1, 1] == pytest.approx(26 / 9)


def test_lidar_map_layout_scaling_and_tiling():
    history = np.stack([np.full(720, n + 1.0) for n in range(10)])  # scan n reads n + 1 m everywhere
    history[9, :9] = 0.0  # the newest scan's first bin: no returns
    m = lidar_map(history)
    assert m.shape == (80, 80)
    for n in range(10):
        np.testing.assert_allclose(m[2 * n, 1:], 2 * (n + 1) / 30 - 1, rtol=1e-6)
        np.testing.assert_allclose(m[2 * n + 1, 1:], 2 * (n + 1) / 30 - 1, rtol=1e-6)
    assert m[18, 0] == -1.0 and m[19, 0] == -1.0  # 0 m scaled
    for k in range(1, 4):
        np.testing.assert_array_equal(m[20 * k:20 * (k + 1)], m[:20])
    with pytest.raises(CrowdFMError, match="history"):
        lidar_map(history[:9])


# ------------------------------------------------------------------------------------------------ subgoal
def test_pure_pursuit_on_a_straight_path():
    path = np.array([[-5.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(pure_pursuit_point(path, (0.0, 0.5)), [np.sqrt(4 - 0.25), 0.0])
    np.testing.assert_allclose(pure_pursuit_point(path, (0.0, 3.0)), [0.0, 0.0])  # farther than 2 m: the closest point
    np.testing.assert_allclose(pure_pursuit_point(path, (9.0, 0.0)), [10.0, 0.0])  # the end within 2 m: the end


def test_pure_pursuit_around_a_corner():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 5.0]])
    np.testing.assert_allclose(pure_pursuit_point(path, (0.0, 0.0)), [1.0, np.sqrt(3.0)])
    dup = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 5.0]])  # a zero-length segment is skipped
    np.testing.assert_allclose(pure_pursuit_point(dup, (0.0, 0.0)), [1.0, np.sqrt(3.0)])
    np.testing.assert_allclose(pure_pursuit_point(np.array([[2.0, 1.0]]), (0.0, 0.0)), [2.0, 1.0])


@settings(max_examples=80, deadline=None, derandomize=True, database=None)
@given(st.lists(st.tuples(st.floats(-6, 6), st.floats(-6, 6)), min_size=2, max_size=6),
       st.tuples(st.floats(-3, 3), st.floats(-3, 3)))
def test_pure_pursuit_point_is_on_the_path_and_lookahead_away_when_it_can_be(vertices, position):
    path = np.array(vertices, float)
    x = np.array(position)
    goal = pure_pursuit_point(path, x, 2.0)
    seg_start, seg = path[:-1], np.diff(path, axis=0)
    lengths = np.hypot(*seg.T)
    ok = lengths > 1e-9
    t = np.clip(np.einsum("ij,ij->i", goal - seg_start[ok], seg[ok]) / lengths[ok] ** 2, 0, 1)
    off_path = np.min(np.hypot(*(seg_start[ok] + t[:, None] * seg[ok] - goal).T)) if ok.any() else 0.0
    assert off_path < 1e-6 or np.allclose(goal, path[-1])  # on the path (the circle crossing lies on a segment)
    d = float(np.hypot(*(goal - x)))
    near = np.min(np.hypot(*(seg_start[ok] + np.clip(np.einsum("ij,ij->i", x - seg_start[ok], seg[ok])
                                                     / lengths[ok] ** 2, 0, 1)[:, None] * seg[ok] - x).T)) if ok.any() else d
    if near <= 2.0 and not np.allclose(goal, path[-1]):
        assert d == pytest.approx(2.0, abs=1e-6)


# ------------------------------------------------------------------------------------------------ the builder
def test_the_builder_keeps_the_last_ten_scans_oldest_first_and_assembles_19202_values():
    inputs = DrlVoInputs()
    ranges = np.full(1080, 10.0)
    x = inputs.observe(sensors(ranges, people=[[2.0, 0.0, 1.0, -1.0]], path=[[0, 0], [10, 0]], **HOKUYO))
    assert x.shape == (OBS_SIZE,) and x.dtype == np.float32
    np.testing.assert_allclose(x[-2:], [1.0, 0.0])  # the subgoal (2, 0) scaled by 1/2
    assert x[8 * 80 + 40] == pytest.approx(0.5) and x[6400 + 8 * 80 + 40] == pytest.approx(-0.5)  # (1, -1) / 2
    np.testing.assert_allclose(x[12800:19200], -1.0)  # no returns: 0 m, scaled to -1
    for k in range(12):  # scan k reads k + 1 m on every beam
        x = inputs.observe(sensors(np.full(1080, k + 1.0), range_max=30.0, **HOKUYO))
    scan = x[12800:19200].reshape(80, 80)
    np.testing.assert_allclose(scan[0::2][:10, 0], [2 * (k + 1) / 30 - 1 for k in range(2, 12)], rtol=1e-6)
    np.testing.assert_allclose(inputs.last_scan, 12.0)


def test_the_history_is_filled_with_the_first_scan_until_ten_have_come():
    inputs = DrlVoInputs()
    x = inputs.observe(sensors(np.full(1080, 4.0), **HOKUYO))
    np.testing.assert_allclose(x[12800:19200], 2 * 4.0 / 30 - 1, rtol=1e-6)
    inputs.reset()
    assert not inputs.last_scan.any()


def test_assemble_order():
    x = assemble(np.ones((2, 80, 80)), np.full((80, 80), 0.25), np.array([1.0, -2.0]))
    assert x.shape == (19202,)
    assert np.all(x[:12800] == 0.5) and np.all(x[12800:19200] == 0.25)
    np.testing.assert_allclose(x[19200:], [0.5, -1.0])
