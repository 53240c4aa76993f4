import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.sim.lidar import Lidar, LidarConfig


def reference_scan(lidar: Lidar, pose, walls, centres, radii) -> np.ndarray:
    """Slow per-beam loop in the world frame: nearest outline crossing at t >= 0, else the maximum range."""
    x, y, th = pose
    out = []
    for a in lidar.angles:
        dx, dy = math.cos(th + a), math.sin(th + a)
        best = lidar.config.range
        for x1, y1, x2, y2 in walls:
            ex, ey = x2 - x1, y2 - y1
            den = dx * ey - dy * ex
            if den == 0:
                continue
            px, py = x1 - x, y1 - y
            t, u = (px * ey - py * ex) / den, (px * dy - py * dx) / den
            if t >= 0 and 0 <= u <= 1:
                best = min(best, t)
        for (cx, cy), r in zip(centres, radii):
            wx, wy = cx - x, cy - y
            b = dx * wx + dy * wy
            disc = b * b - (wx * wx + wy * wy) + r * r
            if disc < 0:
                continue
            for t in (b - math.sqrt(disc), b + math.sqrt(disc)):
                if t >= 0:
                    best = min(best, t)
                    break
        out.append(best)
    return np.array(out)


def random_scene(rng, n_walls, n_circles, extent=12.0):
    start = rng.uniform(-extent, extent, (n_walls, 2))
    walls = np.concatenate([start, start + rng.uniform(-4, 4, (n_walls, 2))], axis=1)  # (W, 4)
    centres = rng.uniform(-extent, extent, (n_circles, 2))
    radii = rng.uniform(0.1, 1.0, n_circles)
    pose = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)])
    return pose, walls, centres, radii


@pytest.mark.parametrize("fov", [2 * np.pi, np.radians(270), np.radians(90)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_per_beam_reference_on_random_scenes(fov, seed):
    rng = np.random.default_rng(seed)
    lidar = Lidar(LidarConfig(beams=360, fov=fov, range=8.0, angle_offset=rng.uniform(-1, 1)))
    pose, walls, centres, radii = random_scene(rng, 15, 25)
    ranges = lidar.scan(pose, walls, centres, radii)
    assert ranges.shape == (360,) and ranges.dtype == np.float64
    np.testing.assert_allclose(ranges, reference_scan(lidar, pose, walls, centres, radii), rtol=0, atol=1e-9)
    assert np.any(ranges < 8.0) and np.any(ranges == 8.0)  # the scene exercises both hits and misses


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    beams=st.integers(2, 200),
    fov=st.floats(0.1, 2 * np.pi),
    n_walls=st.integers(0, 6),
    n_circles=st.integers(0, 8),
)
def test_matches_reference_property(seed, beams, fov, n_walls, n_circles):
    rng = np.random.default_rng(seed)
    lidar = Lidar(LidarConfig(beams=beams, fov=fov, range=float(rng.uniform(1, 15))))
    pose, walls, centres, radii = random_scene(rng, n_walls, n_circles, extent=6.0)
    ranges = lidar.scan(pose, walls, centres, radii)
    np.testing.assert_allclose(ranges, reference_scan(lidar, pose, walls, centres, radii), rtol=0, atol=1e-9)
    assert np.all((ranges >= 0) & (ranges <= lidar.config.range))


def test_square_room_closed_form():
    # robot at (1, -0.5) in the square [-2, 2]^2, facing +y: distance to the wall along each beam
    room = np.array([[-2, -2, 2, -2], [2, -2, 2, 2], [2, 2, -2, 2], [-2, 2, -2, -2]], float)
    lidar = Lidar(LidarConfig(beams=8, range=10.0))  # angles -pi, -3pi/4, ..., 3pi/4 in the ego frame
    ranges = lidar.scan([1.0, -0.5, np.pi / 2], room, np.zeros((0, 2)), np.zeros(0))
    # ego angle a -> world angle a + pi/2; the nearest of the four wall lines the beam runs towards
    world = lidar.angles + np.pi / 2
    expected = []
    for w in world:
        c, s = np.cos(w), np.sin(w)
        cands = [(2 - 1) / c if c > 1e-12 else np.inf, (-2 - 1) / c if c < -1e-12 else np.inf,
                 (2 + 0.5) / s if s > 1e-12 else np.inf, (-2 + 0.5) / s if s < -1e-12 else np.inf]
        expected.append(min(cands))
    np.testing.assert_allclose(ranges, expected, atol=1e-12)
    # behind = south, right = east, ahead = north, left = west
    np.testing.assert_allclose(ranges[[0, 2, 4, 6]], [1.5, 1.0, 2.5, 3.0], atol=1e-12)


def test_circle_straight_ahead_and_occlusion():
    lidar = Lidar(LidarConfig(beams=720, range=10.0))
    pose = np.array([1.0, 2.0, 0.3])
    ahead = pose[:2] + 4.0 * np.array([np.cos(0.3), np.sin(0.3)])
    forward = int(np.argmin(np.abs(lidar.angles)))
    assert lidar.angles[forward] == pytest.approx(0.0, abs=1e-12)
    ranges = lidar.scan(pose, np.zeros((0, 4)), ahead[None], [0.5])
    assert ranges[forward] == pytest.approx(3.5, abs=1e-12)
    hits = np.flatnonzero(ranges < 10.0)
    # beams within asin(0.5 / 4) of straight ahead hit, the others miss
    np.testing.assert_array_equal(hits, np.flatnonzero(np.abs(lidar.angles) < np.arcsin(0.5 / 4.0)))
    # a wall across the view at 2 m occludes the circle
    n = np.array([-np.sin(0.3), np.cos(0.3)])
    mid = pose[:2] + 2.0 * np.array([np.cos(0.3), np.sin(0.3)])
    wall = np.concatenate([mid - 3 * n, mid + 3 * n])[None]
    assert lidar.scan(pose, wall, ahead[None], [0.5])[forward] == pytest.approx(2.0, abs=1e-12)


def test_robot_inside_circle_sees_far_side_and_zero_obstacles_give_max_range():
    lidar = Lidar(LidarConfig(beams=64, range=5.0))
    np.testing.assert_array_equal(lidar.scan([0, 0, 0], [], [], []), 5.0)
    ranges = lidar.scan([0.1, 0.0, 0.0], [], [[0.0, 0.0]], [1.0])
    np.testing.assert_allclose(ranges, reference_scan(lidar, [0.1, 0.0, 0.0], [], [[0.0, 0.0]], [1.0]), atol=1e-12)
    assert ranges[np.argmin(np.abs(lidar.angles))] == pytest.approx(0.9)


def test_out_of_range_obstacles_are_ignored():
    lidar = Lidar(LidarConfig(beams=90, range=3.0))
    ranges = lidar.scan([0, 0, 0], [[5, -5, 5, 5]], [[0, 4.0]], [0.5])
    np.testing.assert_array_equal(ranges, 3.0)
    assert lidar.points(ranges).shape == (0, 2)


def test_beam_angles_full_circle_has_no_duplicate_and_partial_fov_covers_the_ends():
    full = Lidar(LidarConfig(beams=4))
    np.testing.assert_allclose(full.angles, [-np.pi, -np.pi / 2, 0, np.pi / 2])
    part = Lidar(LidarConfig(beams=3, fov=np.pi, angle_offset=0.25))
    np.testing.assert_allclose(part.angles, [0.25 - np.pi / 2, 0.25, 0.25 + np.pi / 2])


def test_points_are_the_returns_in_the_ego_frame():
    lidar = Lidar(LidarConfig(beams=360, range=10.0))
    pose = np.array([3.0, -1.0, 1.0])
    wall_x = 6.0  # a long vertical wall at world x = 6
    ranges = lidar.scan(pose, [[wall_x, -50, wall_x, 50]], [], [])
    pts = lidar.points(ranges)
    assert len(pts) == np.count_nonzero(ranges < 10.0) > 0
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = pose[:2] + pts @ np.array([[c, s], [-s, c]])  # ego -> world
    np.testing.assert_allclose(world[:, 0], wall_x, atol=1e-9)


def test_noise_is_seeded_and_only_on_returns():
    lidar = Lidar(LidarConfig(beams=180, range=4.0, noise=0.05))
    scene = ([0, 0, 0], [[2, -1, 2, 1]], [], [])
    a = lidar.scan(*scene, rng=np.random.default_rng(7))
    b = lidar.scan(*scene, rng=np.random.default_rng(7))
    clean = Lidar(LidarConfig(beams=180, range=4.0)).scan(*scene)
    np.testing.assert_array_equal(a, b)
    hit = clean < 4.0
    np.testing.assert_array_equal(a[~hit], 4.0)
    err = a[hit] - clean[hit]
    assert 0.02 < err.std() < 0.08 and np.all(err != 0)
    with pytest.raises(CrowdFMError, match="rng"):
        lidar.scan(*scene)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"beams": 1}, "beams"), ({"fov": 0.0}, "fov"), ({"fov": 7.0}, "fov"), ({"range": -1.0}, "range"),
     ({"noise": -0.1}, "noise"), ({"angle_offset": float("nan")}, "angle_offset")],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        LidarConfig(**kwargs)


def test_bad_inputs_name_the_argument():
    lidar = Lidar(LidarConfig(beams=8))
    with pytest.raises(CrowdFMError, match="pose"):
        lidar.scan([0, 0], [], [], [])
    with pytest.raises(CrowdFMError, match="walls"):
        lidar.scan([0, 0, 0], [[0, 0, 1]], [], [])
    with pytest.raises(CrowdFMError, match="radii"):
        lidar.scan([0, 0, 0], [], [[1, 1]], [0.1, 0.2])
    with pytest.raises(CrowdFMError, match="centres"):
        lidar.scan([0, 0, 0], [], [[1, np.nan]], [0.1])
    with pytest.raises(CrowdFMError, match="ranges"):
        lidar.points(np.ones(7))


@pytest.mark.parametrize("fov, bearing", [(2 * np.pi, np.pi), (2 * np.pi, -np.pi + 1e-3), (np.pi, np.pi / 2)])
def test_circle_window_straddling_the_first_and_last_beam(fov, bearing):
    # behind the robot the window wraps from the last beam to beam 0; at a partial fov's edge it is cut
    lidar = Lidar(LidarConfig(beams=400, fov=fov, range=10.0))
    centre = 3.0 * np.array([[np.cos(bearing), np.sin(bearing)]])
    ranges = lidar.scan([0, 0, 0], [], centre, [0.6])
    np.testing.assert_allclose(ranges, reference_scan(lidar, [0, 0, 0], [], centre, [0.6]), atol=1e-12)
    gap = np.abs(np.angle(np.exp(1j * (lidar.angles - bearing))))  # (B,) angle from each beam to the centre
    np.testing.assert_array_equal(ranges < 10.0, gap < np.arcsin(0.6 / 3.0))
    assert ranges[0] < 10.0 if fov == 2 * np.pi else ranges[-1] < 10.0
