import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.sim.perception import TrackerConfig, downsample_points, ego_to_world, track_pedestrians, world_to_ego

finite = st.floats(-50, 50, allow_nan=False)
poses = arrays(np.float64, 3, elements=finite)


# frames ---------------------------------------------------------------------------------------------------
@settings(max_examples=50, deadline=None)
@given(poses, arrays(np.float64, (4, 3, 2), elements=finite))
def test_frame_round_trip_and_isometry(pose, xy):
    ego = world_to_ego(pose, xy)
    assert ego.shape == xy.shape
    np.testing.assert_allclose(ego_to_world(pose, ego), xy, atol=1e-9)
    # distances to the robot are preserved
    np.testing.assert_allclose(np.linalg.norm(ego, axis=-1), np.linalg.norm(xy - pose[:2], axis=-1), atol=1e-9)


def test_world_to_ego_closed_form():
    pose = [2.0, 1.0, np.pi / 2]  # at (2, 1) facing +y: world +y is ego forward, world -x is ego left
    np.testing.assert_allclose(world_to_ego(pose, [2.0, 4.0]), [3.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(world_to_ego(pose, [[0.0, 1.0], [2.0, 1.0]]), [[0.0, 2.0], [0.0, 0.0]], atol=1e-12)
    with pytest.raises(CrowdFMError, match="pose"):
        world_to_ego([0, 0], [1, 1])
    with pytest.raises(CrowdFMError, match="xy"):
        ego_to_world([0, 0, 0], [1, 1, 1])


# downsampling -----------------------------------------------------------------------------------------------
def reference_downsample(points, voxel, num_points):
    groups: dict[tuple[int, int], list] = {}
    for p in points:
        groups.setdefault((int(np.floor(p[0] / voxel)), int(np.floor(p[1] / voxel))), []).append(p)
    cents = sorted((np.mean(g, axis=0) for g in groups.values()), key=lambda c: np.hypot(*c))
    return cents[:num_points]


def rows_within(a, cut):
    """The rows of `a` (n, 2) closer than `cut` to the origin, in lexicographic order."""
    a = a[np.hypot(a[:, 0], a[:, 1]) < cut]
    return a[np.lexsort(np.round(a, 9).T[::-1])]


@settings(max_examples=40, deadline=None)
@given(
    pts=arrays(np.float64, st.tuples(st.integers(0, 300), st.just(2)), elements=st.floats(-8, 8, allow_nan=False)),
    voxel=st.floats(0.05, 1.0),
    num_points=st.integers(1, 120),
)
def test_downsample_matches_reference(pts, voxel, num_points):
    out, mask = downsample_points(pts, voxel=voxel, num_points=num_points)
    assert out.shape == (num_points, 2) and mask.shape == (num_points,) and mask.dtype == bool
    ref = reference_downsample(pts, voxel, num_points)
    assert mask.sum() == len(ref) and np.all(mask[: len(ref)]) and not np.any(mask[len(ref):])
    np.testing.assert_array_equal(out[~mask], 0.0)
    d = np.hypot(out[mask, 0], out[mask, 1])
    assert np.all(np.diff(d) >= 0)  # nearest first
    np.testing.assert_allclose(d, [np.hypot(*c) for c in ref], atol=1e-9)
    # the same voxel centroids, as sets of rows (equal distances may come in either order)
    cut = d[-1] - 1e-9 if len(d) else 0.0  # rows at the cut-off distance may tie with left-out ones
    np.testing.assert_allclose(rows_within(out[mask], cut), rows_within(np.array(ref).reshape(-1, 2), cut), atol=1e-9)


def test_downsample_one_point_per_voxel_and_nearest_kept():
    # a dense line of points along x (2 cm apart) from 0.5 to 5.5 m, and one far point
    line = np.stack([np.linspace(0.5, 5.5, 251), np.full(251, 0.05)], axis=1)
    pts = np.concatenate([line, [[9.0, 9.0]]])
    out, mask = downsample_points(pts, voxel=0.5, num_points=4)
    assert mask.all()
    # voxels [0.5, 1), [1, 1.5), ... : centroids of their points, nearest first
    np.testing.assert_allclose(out[:, 0], [0.74, 1.24, 1.74, 2.24], atol=1e-9)
    np.testing.assert_allclose(out[:, 1], 0.05)
    out, mask = downsample_points(pts, voxel=0.5, num_points=20)
    assert mask.sum() == 12 and np.allclose(out[11], [9.0, 9.0])  # 10 line voxels + the end point at 5.5 + far


def test_downsample_empty_and_bad_input():
    out, mask = downsample_points(np.zeros((0, 2)), num_points=5)
    assert out.shape == (5, 2) and not mask.any()
    with pytest.raises(ConfigError, match="voxel"):
        downsample_points(np.zeros((3, 2)), voxel=0.0)
    with pytest.raises(ConfigError, match="num_points"):
        downsample_points(np.zeros((3, 2)), num_points=0)
    with pytest.raises(CrowdFMError, match="points"):
        downsample_points(np.zeros((3, 3)))
    with pytest.raises(CrowdFMError, match="points"):
        downsample_points([[np.nan, 0.0]])


# tracking ---------------------------------------------------------------------------------------------------
def test_tracks_are_nearest_visible_in_ego_frame():
    pose = np.array([1.0, 1.0, np.pi / 2])  # facing +y
    positions = np.array([[1, 4], [1, 2], [3, 1], [1, -20], [0, 1], [1, 1.5]], float)
    velocities = np.array([[1, 0], [0, 1], [0, 0], [0, 0], [2, 2], [5, 5]], float)
    valid = np.array([True, True, True, True, True, False])
    peds, mask = track_pedestrians(pose, positions, velocities, valid, TrackerConfig(num_peds=5, range=10.0))
    # visible: (1,2) at 1 m ahead, (0,1) at 1 m left, (3,1) at 2 m right, (1,4) at 3 m ahead; (1,-20) too far;
    # the invalid one is ignored. Ties keep input order.
    assert mask.tolist() == [True, True, True, True, False]
    np.testing.assert_allclose(peds[:4, :2], [[1, 0], [0, 1], [0, -2], [3, 0]], atol=1e-12)
    # velocities: world velocity rotated by -theta (world +x is ego -y), not relative to the robot
    np.testing.assert_allclose(peds[:4, 2:], [[1, 0], [2, -2], [0, 0], [0, -1]], atol=1e-12)
    np.testing.assert_array_equal(peds[4], 0.0)


def test_field_of_view_and_num_peds_limit():
    pose = np.zeros(3)
    angles = np.radians([0, 40, 80, 120, 170, -100, -30])
    positions = 2.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1) * np.arange(1, 8)[:, None] / 4
    valid = np.ones(7, bool)
    peds, mask = track_pedestrians(pose, positions, np.zeros((7, 2)), valid, TrackerConfig(fov=np.radians(180)))
    kept = np.degrees(np.arctan2(peds[mask, 1], peds[mask, 0]))
    np.testing.assert_allclose(kept, [0, 40, 80, -30], atol=1e-9)
    peds, mask = track_pedestrians(pose, positions, np.zeros((7, 2)), valid, TrackerConfig(num_peds=2))
    assert mask.tolist() == [True, True] and np.allclose(np.hypot(peds[:, 0], peds[:, 1]), [0.5, 1.0])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 30), num_peds=st.integers(1, 12))
def test_tracking_properties(seed, n, num_peds):
    rng = np.random.default_rng(seed)
    pose = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    positions = rng.uniform(-12, 12, (n, 2))
    velocities = rng.normal(size=(n, 2))
    valid = rng.random(n) < 0.8
    cfg = TrackerConfig(num_peds=num_peds, range=8.0, fov=np.radians(240))
    peds, mask = track_pedestrians(pose, positions, velocities, valid, cfg)
    # reference: loop over the pedestrians, rotate by -theta by hand, sort by distance
    c, sn = np.cos(pose[2]), np.sin(pose[2])
    rows = []
    for (x, y), (vx, vy), ok in zip(positions, velocities, valid):
        ex, ey = c * (x - pose[0]) + sn * (y - pose[1]), -sn * (x - pose[0]) + c * (y - pose[1])
        if ok and np.hypot(ex, ey) <= 8.0 and abs(np.arctan2(ey, ex)) <= np.radians(120):
            rows.append([ex, ey, c * vx + sn * vy, -sn * vx + c * vy])
    rows = sorted(rows, key=lambda r: np.hypot(r[0], r[1]))[:num_peds]
    assert mask.tolist() == [True] * len(rows) + [False] * (num_peds - len(rows))
    np.testing.assert_allclose(peds[mask], np.array(rows).reshape(-1, 4), atol=1e-9)
    np.testing.assert_array_equal(peds[~mask], 0.0)


def test_noise_and_dropout_are_seeded_and_have_the_configured_size():
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.arange(-10, 10) + 0.5, np.arange(-10, 10) + 0.5)
    positions = np.stack([gx.ravel(), gy.ravel()], axis=1)  # (400, 2) a grid 1 m apart (unambiguous matching)
    velocities = rng.normal(size=(400, 2))
    valid = np.ones(400, bool)
    exact = TrackerConfig(num_peds=400, range=20.0)
    noisy = TrackerConfig(num_peds=400, range=20.0, position_noise=0.1, velocity_noise=0.2)
    clean, cmask = track_pedestrians([0, 0, 0], positions, velocities, valid, exact)
    a, amask = track_pedestrians([0, 0, 0], positions, velocities, valid, noisy, np.random.default_rng(3))
    b, _ = track_pedestrians([0, 0, 0], positions, velocities, valid, noisy, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert amask.sum() == cmask.sum() == 400
    # match tracks to the truth by nearest position: the error has the configured spread
    order = np.argmin(np.linalg.norm(a[amask, None, :2] - clean[None, cmask, :2], axis=2), axis=1)
    err = a[amask] - clean[cmask][order]
    assert 0.08 < err[:, :2].std() < 0.12 and 0.16 < err[:, 2:].std() < 0.24
    dropped = TrackerConfig(num_peds=400, range=20.0, dropout=0.3)
    _, dmask = track_pedestrians([0, 0, 0], positions, velocities, valid, dropped, np.random.default_rng(5))
    assert 0.6 < dmask.sum() / cmask.sum() < 0.8
    with pytest.raises(CrowdFMError, match="rng"):
        track_pedestrians([0, 0, 0], positions, velocities, valid, noisy)


def test_tracking_empty_crowd_and_bad_input():
    peds, mask = track_pedestrians([0, 0, 0], np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))
    assert peds.shape == (10, 4) and not mask.any()
    with pytest.raises(CrowdFMError, match="velocities"):
        track_pedestrians([0, 0, 0], np.zeros((3, 2)), np.zeros((2, 2)), np.ones(3, bool))
    with pytest.raises(CrowdFMError, match="valid"):
        track_pedestrians([0, 0, 0], np.zeros((3, 2)), np.zeros((3, 2)), np.ones(2, bool))
    with pytest.raises(CrowdFMError, match="positions"):
        track_pedestrians([0, 0, 0], [[np.inf, 0.0]], [[0.0, 0.0]], [True])
    # an invalid slot may hold anything
    peds, mask = track_pedestrians([0, 0, 0], [[np.nan, 0.0], [1.0, 0.0]], [[0, 0], [0, 0]], [False, True])
    assert mask.sum() == 1 and np.allclose(peds[0], [1, 0, 0, 0])


@pytest.mark.parametrize(
    "kwargs, field",
    [({"num_peds": 0}, "num_peds"), ({"position_noise": -1.0}, "position_noise"),
     ({"velocity_noise": np.nan}, "velocity_noise"), ({"dropout": 1.0}, "dropout"), ({"fov": 0.0}, "fov"),
     ({"range": 0.0}, "range")],
)
def test_tracker_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        TrackerConfig(**kwargs)
