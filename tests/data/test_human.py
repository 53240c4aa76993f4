import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.data.human import (
    HumanConfig,
    human_samples,
    infer_frame_step,
    load_tracks,
    scene_name,
)
from crowdfm.errors import ConfigError, DataError
from crowdfm.paths import shared_subdir
from crowdfm.trajectory import DEFAULT_BASIS

NO_SCAN = HumanConfig(scan=False)
TIMES = DEFAULT_BASIS.times  # (50,)


def write_tracks(path: Path, people: dict[int, tuple[np.ndarray, np.ndarray]]) -> Path:
    """people: id -> (frames (T,), xy (T, 2)); rows written in frame order, tab-separated like ETH/UCY."""
    rows = [(f, pid, x, y) for pid, (frames, xy) in people.items() for f, (x, y) in zip(frames, xy)]
    rows.sort()
    path.write_text("".join(f"{f:.1f}\t{pid:.1f}\t{float(x)!r}\t{float(y)!r}\n" for f, pid, x, y in rows))
    return path


def straight(start, velocity, frames, step=10, dt=0.4):
    """Positions (T, 2) of a constant-velocity walk sampled at `frames`."""
    t = (np.asarray(frames) - frames[0]) / step * dt
    return np.asarray(start, float) + t[:, None] * np.asarray(velocity, float)


def rot(theta):
    """World -> ego rotation matrix for ego heading theta."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]])


@pytest.fixture
def two_walkers(tmp_path):
    """A walks along +x at 1.2 m/s from the origin; B walks along +y at 0.8 m/s from (4, -3). Frames 0..300."""
    frames = np.arange(0, 310, 10)
    return write_tracks(tmp_path / "walkers.txt", {
        1: (frames, straight((0, 0), (1.2, 0), frames)),
        2: (frames, straight((4, -3), (0, 0.8), frames)),
    })


def by_person(samples):
    out = {}
    for s in samples:
        out.setdefault(s.ped_id, []).append(s)
    return out


def test_two_walkers_exact(two_walkers):
    samples = list(human_samples(two_walkers, config=NO_SCAN))
    people = by_person(samples)
    # 31 frames: the present needs 2 frames before it and 13 after it
    assert [s.frame for s in people[1]] == list(range(20, 180, 10))
    assert [s.frame for s in people[2]] == list(range(20, 180, 10))
    for s in people[1]:
        t = s.frame / 10 * 0.4
        o = s.observation
        np.testing.assert_allclose(o.velocity, [1.2, 0.0], atol=1e-5)
        np.testing.assert_allclose(o.acceleration, [0.0, 0.0], atol=1e-4)
        assert o.peds_mask.sum() == 1
        np.testing.assert_allclose(o.peds[0], [4 - 1.2 * t, -3 + 0.8 * t, 0.0, 0.8], atol=1e-5)
        np.testing.assert_allclose(s.future, np.stack([1.2 * TIMES, 0 * TIMES], 1), atol=1e-5)
        np.testing.assert_allclose(o.subgoal, [3.0, 0.0], atol=1e-5)
        np.testing.assert_allclose(o.heading, [1.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(o.goal, [1.2 * 12.0 - 1.2 * t, 0.0], atol=1e-4)
        assert s.speed == pytest.approx(1.2)
        assert not o.points_mask.any()
    for s in people[2]:
        t = s.frame / 10 * 0.4
        o = s.observation  # ego x = world +y, ego y = world -x
        np.testing.assert_allclose(o.velocity, [0.8, 0.0], atol=1e-5)
        np.testing.assert_allclose(o.peds[0], [3 - 0.8 * t, 4 - 1.2 * t, 0.0, -1.2], atol=1e-5)
        np.testing.assert_allclose(s.future, np.stack([0.8 * TIMES, 0 * TIMES], 1), atol=1e-5)
        assert s.speed == pytest.approx(0.8)
        assert s.scene == "walkers" and s.source == "walkers"


@given(theta=st.floats(-math.pi, math.pi), speed=st.floats(0.3, 2.0), other=st.tuples(st.floats(-9, 9), st.floats(-9, 9)),
       other_vel=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)))
@settings(max_examples=25, deadline=None)
def test_straight_walk_any_direction(theta, speed, other, other_vel):
    """Ego frame = position + velocity direction: the other person is R(-theta)(p_other - p_ego) there."""
    frames = np.arange(0, 160, 10)
    vel = speed * np.array([math.cos(theta), math.sin(theta)])
    a, b = straight((1.0, 2.0), vel, frames), straight(np.add((1.0, 2.0), other), other_vel, frames)
    with tempfile.TemporaryDirectory() as d:
        path = write_tracks(Path(d) / "x.txt", {7: (frames, a), 9: (frames, b)})
        samples = [s for s in human_samples(path, config=NO_SCAN) if s.ped_id == 7]
    assert [s.frame for s in samples] == [20]
    o, i = samples[0].observation, 2
    np.testing.assert_allclose(o.velocity, [speed, 0.0], atol=1e-5)
    np.testing.assert_allclose(samples[0].future, np.stack([speed * TIMES, 0 * TIMES], 1), atol=1e-4)
    rel = rot(theta) @ (b[i] - a[i])
    if np.linalg.norm(rel) <= 10.0:
        assert o.peds_mask.tolist() == [True] + [False] * 9
        np.testing.assert_allclose(o.peds[0, :2], rel, atol=1e-4)
        np.testing.assert_allclose(o.peds[0, 2:], rot(theta) @ np.asarray(other_vel), atol=1e-4)
    else:
        assert not o.peds_mask.any()


def test_curved_future_matches_interp_reference(tmp_path):
    """A person on a circle of radius 5 at 1.25 m/s: the future is the track linearly interpolated (np.interp)."""
    frames = np.arange(0, 400, 10)
    t = frames / 10 * 0.4
    xy = 5 * np.stack([np.cos(0.25 * t), np.sin(0.25 * t)], 1)
    path = write_tracks(tmp_path / "circle.txt", {3: (frames, xy)})
    samples = list(human_samples(path, config=NO_SCAN))
    assert len(samples) == len(frames) - 2 - 13
    for s in samples:
        i = int(np.flatnonzero(frames == s.frame)[0])
        ref = np.stack([np.interp(t[i] + TIMES, t, xy[:, k]) for k in (0, 1)], 1)  # (50, 2) world
        vel = (xy[i] - xy[i - 1]) / 0.4
        theta = math.atan2(vel[1], vel[0])
        np.testing.assert_allclose(s.future, (ref - xy[i]) @ rot(theta).T, atol=1e-5)
        acc = (vel - (xy[i - 1] - xy[i - 2]) / 0.4) / 0.4
        np.testing.assert_allclose(s.observation.acceleration, rot(theta) @ acc, atol=1e-5)
        # subgoal: 3 m of arc ahead on the recorded polyline, i.e. ~2 * 5 sin(0.3) = 2.955 m straight ahead
        remaining = (len(frames) - 1 - i) * 10 * math.sin(0.05)  # polyline length left (chords of 0.4 s)
        dist = np.linalg.norm(s.observation.subgoal)
        assert dist == pytest.approx(2 * 5 * math.sin(0.3), abs=2e-3) if remaining >= 3.0 else dist < 2.96
        assert s.speed == pytest.approx(np.sum(np.linalg.norm(np.diff(ref, axis=0), axis=1)) / 5.0)


def reference_sample_frames(frames: np.ndarray, step: int) -> list[int]:
    """Plain loop: frames f with f - 2 step .. f + 13 step all recorded."""
    have = set(frames.tolist())
    return [int(f) for f in frames if all(f + k * step in have for k in range(-2, 14))]


def test_gap_is_not_interpolated(tmp_path):
    frames = np.array([f for f in range(0, 510, 10) if f != 250])
    path = write_tracks(tmp_path / "gap.txt", {1: (frames, straight((0, 0), (1, 0), frames))})
    got = [s.frame for s in human_samples(path, config=NO_SCAN)]
    assert got == list(range(20, 120, 10)) + list(range(280, 380, 10))
    assert got == reference_sample_frames(frames, 10)


@given(st.lists(st.booleans(), min_size=10, max_size=60), st.sampled_from([1, 6, 10]), st.integers(0, 50))
@settings(max_examples=30, deadline=None)
def test_sample_frames_match_loop_reference(keep, step, offset):
    """Random missing frames, any frame step and origin: samples exactly where the window is complete."""
    frames = offset + step * np.flatnonzero([True, True] + keep)  # two first frames fix the step as most common
    frames = np.r_[frames, frames[-1] + step * np.arange(1, 41)]  # and a run long enough to be the most common step
    with tempfile.TemporaryDirectory() as d:
        path = write_tracks(Path(d) / "g.txt", {1: (frames, straight((0, 0), (0.5, 0.5), frames, step))})
        assert infer_frame_step(load_tracks(path)) == step
        got = [s.frame for s in human_samples(path, config=NO_SCAN)]
    assert got == reference_sample_frames(frames, step)


def test_frame_step_inferred_per_file(tmp_path, two_walkers):
    """Same walk recorded with frame step 6 starting at frame 3 gives the same samples (times are steps x 0.4 s)."""
    frames = 3 + 6 * np.arange(31)
    path = write_tracks(tmp_path / "six.txt", {
        1: (frames, straight((0, 0), (1.2, 0), frames, step=6)),
        2: (frames, straight((4, -3), (0, 0.8), frames, step=6)),
    })
    a, b = list(human_samples(two_walkers, config=NO_SCAN)), list(human_samples(path, config=NO_SCAN))
    assert len(a) == len(b) == 32
    for x, y in zip(a, b):
        assert (y.frame - 3) // 6 == x.frame // 10
        np.testing.assert_allclose(x.future, y.future, atol=1e-5)
        np.testing.assert_allclose(x.observation.peds, y.observation.peds, atol=1e-5)


def test_frame_step_must_divide_every_difference(tmp_path):
    frames = np.array([0, 10, 20, 30, 35])
    path = write_tracks(tmp_path / "odd.txt", {1: (frames, np.zeros((5, 2)))})
    with pytest.raises(DataError, match=r"odd\.txt.*frame step inferred as 10.*\[5\]"):
        human_samples(path)


def test_stationary_person_faces_where_they_go(tmp_path):
    """Standing still for 5 frames, then walking along +y: the ego x axis points along +y."""
    frames = np.arange(0, 300, 10)
    t = frames / 10 * 0.4
    xy = np.stack([np.zeros_like(t), np.maximum(t - 2.0, 0.0) * 1.0], 1)  # starts walking at t = 2 s
    path = write_tracks(tmp_path / "still.txt", {1: (frames, xy)})
    first = next(iter(human_samples(path, config=NO_SCAN)))
    assert first.frame == 20
    np.testing.assert_allclose(first.observation.velocity, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(first.observation.heading, [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(first.future[-1], [3.8, 0.0], atol=1e-5)  # walks from t = 2 s to 5.8 s at 1 m/s


def test_never_moving_person_uses_world_axes(tmp_path):
    frames = np.arange(0, 200, 10)
    path = write_tracks(tmp_path / "statue.txt", {1: (frames, np.full((20, 2), 2.5))})
    s = next(iter(human_samples(path, config=NO_SCAN)))
    np.testing.assert_array_equal(s.observation.heading, [1.0, 0.0])
    np.testing.assert_array_equal(s.future, np.zeros((50, 2)))
    assert s.speed == 0.0
    assert list(human_samples(path, min_speed=0.1, config=NO_SCAN)) == []


def test_nearest_ten_within_range(tmp_path):
    """15 standing people at distances 1..15 m: the 10 nearest within 10 m, nearest first, all at rest."""
    frames = np.arange(0, 160, 10)
    people = {0: (frames, straight((0, 0), (1, 0), frames))}
    for k in range(1, 16):
        people[k] = (frames, np.tile([[0.8, float(k)]], (16, 1)))  # beside A's position at frame 20
    path = write_tracks(tmp_path / "many.txt", people)
    s = next(s for s in human_samples(path, config=NO_SCAN) if s.ped_id == 0)
    o = s.observation
    assert o.peds_mask.all()
    np.testing.assert_allclose(o.peds[:, 1], np.arange(1, 11), atol=1e-5)
    np.testing.assert_allclose(o.peds[:, 2:], 0.0, atol=1e-6)
    fewer = next(s for s in human_samples(path, config=HumanConfig(scan=False, ped_range=4.5)) if s.ped_id == 0)
    assert fewer.observation.peds_mask.tolist() == [True] * 4 + [False] * 6
    np.testing.assert_array_equal(fewer.observation.peds[4:], 0.0)


def test_stride_and_min_speed(tmp_path, two_walkers):
    frames = [s.frame for s in human_samples(two_walkers, stride=3, config=NO_SCAN)]
    assert sorted(set(frames)) == [30, 60, 90, 120, 150]
    assert len(frames) == 10
    fast = list(human_samples(two_walkers, min_speed=1.0, config=NO_SCAN))
    assert {s.ped_id for s in fast} == {1}
    with pytest.raises(ConfigError, match="stride"):
        human_samples(two_walkers, stride=0)  # raised at the call, before iterating
    with pytest.raises(ConfigError, match="min_speed"):
        human_samples(two_walkers, min_speed=-1.0)


def test_lidar_scan_sees_the_other_body(two_walkers):
    pytest.importorskip("crowdfm.sim.perception")
    s = next(s for s in human_samples(two_walkers) if s.ped_id == 1)
    o = s.observation
    assert o.points_mask.any()
    centre = o.peds[0, :2]
    # every return lies on B's body outline (radius 0.2), up to the voxel centroid shift
    d = np.linalg.norm(o.points[o.points_mask] - centre, axis=1)
    assert np.all(np.abs(d - 0.2) < 0.16)
    assert np.all(np.linalg.norm(o.points[o.points_mask], axis=1) < np.linalg.norm(centre))


@pytest.mark.parametrize("line, what", [
    ("10\t1\t2.0", "expected 4 columns"),
    ("10\t1\t2.0\t3.0\t4.0", "expected 4 columns"),
    ("10\t1\tabc\t3.0", "non-numeric"),
    ("10\t1\tnan\t3.0", "non-finite"),
    ("10\t1\t2.0\tinf", "non-finite"),
    ("10.5\t1\t2.0\t3.0", "integers"),
    ("0\t1\t5.0\t5.0", "appears twice"),
])
def test_malformed_line_names_file_and_line(tmp_path, line, what):
    path = tmp_path / "bad.txt"
    path.write_text("0\t1\t0.0\t0.0\n\n10\t2\t1.0\t1.0\n" + line + "\n")
    with pytest.raises(DataError, match=rf"bad\.txt:4: .*{what}"):
        load_tracks(path)


def test_missing_or_empty_file(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        load_tracks(tmp_path / "nope.txt")
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(DataError, match="no trajectory rows"):
        load_tracks(tmp_path / "empty.txt")


def test_config_validation():
    with pytest.raises(ConfigError, match="frame_dt"):
        HumanConfig(frame_dt=0.0)
    with pytest.raises(ConfigError, match="num_peds"):
        HumanConfig(num_peds=0)
    assert HumanConfig().horizon_steps == 13


def test_scene_names():
    assert [scene_name(f"/x/{n}.txt") for n in ("biwi_eth", "biwi_hotel", "crowds_zara01", "crowds_zara03",
                                                  "students001", "students003", "uni_examples", "mine")] == \
        ["eth", "hotel", "zara", "zara", "univ", "univ", "univ", "mine"]


SHARED = ["biwi_eth", "biwi_hotel", "crowds_zara01", "crowds_zara03", "students001", "students003", "uni_examples"]


def test_all_shared_files_load(capsys):
    human = shared_subdir("human")
    if human is None:
        pytest.skip("shared human data (../shared/data/human) not present")
    start, counts = time.perf_counter(), {}
    for name in SHARED:
        samples = list(human_samples(human / f"{name}.txt", config=NO_SCAN))
        counts[name] = len(samples)
        assert len(samples) > 500
        for s in samples[:: max(1, len(samples) // 50)]:
            s.observation.validate_finite()
            assert np.all(s.future[0] == 0.0) and s.future.shape == (50, 2)
            assert np.linalg.norm(s.observation.heading) == pytest.approx(1.0, abs=1e-5)
            real = s.observation.peds[s.observation.peds_mask]
            assert np.all(np.linalg.norm(real[:, :2], axis=1) <= 10.0 + 1e-4)
    elapsed = time.perf_counter() - start
    with capsys.disabled():
        print(f"\nhuman samples (no scan, {elapsed:.1f} s): " + ", ".join(f"{k} {v}" for k, v in counts.items()))


def test_other_velocities_are_backward_differences(tmp_path):
    """C appears at frame 20 and accelerates (x = t^2): velocity 0 at its first frame, then (x_f - x_{f-1}) / dt."""
    frames = np.arange(0, 200, 10)
    c_frames = frames[2:]
    t = (c_frames - 20) / 10 * 0.4
    path = write_tracks(tmp_path / "acc.txt", {
        1: (frames, straight((0, 0), (1, 0), frames)),
        2: (c_frames, np.stack([t**2, 0 * t + 2.0], 1)),
    })
    a = {s.frame: s.observation for s in human_samples(path, config=NO_SCAN) if s.ped_id == 1}
    np.testing.assert_allclose(a[20].peds[0, 2:], [0.0, 0.0])
    np.testing.assert_allclose(a[30].peds[0, 2:], [0.4**2 / 0.4, 0.0], atol=1e-6)
    np.testing.assert_allclose(a[40].peds[0, 2:], [(0.8**2 - 0.4**2) / 0.4, 0.0], atol=1e-6)
