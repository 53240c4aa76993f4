"""Traces: storage, the outcome rules against a plain loop, and the distance helper against dense sampling."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import DataError
from crowdfm.eval.trace import Trace, outcome_from_trace, segment_distances

DT = 0.025


def make_trace(xy, peds=None, valid=None, walls=None, goal=(100.0, 100.0), time_limit=1000.0, outcome="timeout",
               t=None, **kw):
    """A trace with the robot at positions xy (T, 2), frames DT apart from t = 0."""
    xy = np.asarray(xy, float)
    T = len(xy)
    peds = np.zeros((T, 0, 2)) if peds is None else np.asarray(peds, float)
    valid = np.ones(peds.shape[:2], bool) if valid is None else valid
    return Trace(t=np.arange(T) * DT if t is None else t, robot=np.c_[xy, np.zeros(T)], peds=peds, ped_valid=valid,
                 walls=np.zeros((0, 4)) if walls is None else walls, goal=np.asarray(goal, float), robot_radius=0.3,
                 ped_collision_distance=0.5, goal_radius=1.0, time_limit=time_limit, outcome=outcome,
                 shortest_path_length=1.0, **kw)


def line(n, speed=1.0):
    """(n, 2) robot positions moving along +x at `speed`."""
    return np.c_[np.arange(n) * DT * speed, np.zeros(n)]


# --- outcome rules ----------------------------------------------------------------------------------
def test_success_when_inside_goal_radius():
    xy = line(200)  # reaches x = 4.0 at frame 160: 5 - 4 = 1.0 is not < 1.0; frame 161 is
    assert outcome_from_trace(make_trace(xy, goal=(5.0, 0.0))) == "success"


def test_pedestrian_collision_needs_a_valid_pedestrian_closer_than_the_threshold():
    xy = line(40)
    peds = np.broadcast_to([[0.5, 0.49], [0.5, -0.45]], (40, 2, 2)).copy()
    valid = np.ones((40, 2), bool)
    valid[:, 1] = False  # the closer one does not exist
    # the first ped is 0.49 m off the robot's line: centre distance < 0.5 around x = 0.5
    assert outcome_from_trace(make_trace(xy, peds, valid)) == "collision_pedestrian"
    peds[:, 0, 1] = 0.51
    with pytest.raises(DataError, match="without an outcome"):
        outcome_from_trace(make_trace(xy, peds, valid))


def test_wall_collision_uses_the_segment_not_its_line():
    xy = line(100)  # x from 0 to 2.475
    beside = np.array([[1.0, 0.29, 2.0, 0.29]])  # parallel, 0.29 m away: collision
    assert outcome_from_trace(make_trace(xy, walls=beside)) == "collision_wall"
    ahead = np.array([[3.0, -1.0, 3.0, 1.0]])  # the robot stops 0.525 m short of it
    beyond_end = np.array([[0.0, 0.5, 0.0, 2.0]])  # its line crosses the path, the segment does not come near
    with pytest.raises(DataError):
        outcome_from_trace(make_trace(xy, walls=np.r_[ahead, beyond_end]))


def test_first_event_in_time_wins_and_collisions_beat_success_within_a_frame():
    xy = line(200)
    goal = (3.0, 0.0)  # success at frame 81 (x = 2.025)
    late_ped = np.zeros((200, 1, 2))
    late_ped[:, 0] = [2.6, 0.0]  # collision from x > 2.1, after the success
    assert outcome_from_trace(make_trace(xy, late_ped, goal=goal)) == "success"
    early_ped = late_ped.copy()
    early_ped[:, 0] = [1.0, 0.0]
    assert outcome_from_trace(make_trace(xy, early_ped, goal=goal)) == "collision_pedestrian"
    same_frame = np.zeros((200, 1, 2))
    same_frame[:, 0] = [2.5, 0.0]  # at frame 81: 2.5 - 2.025 = 0.475 < 0.5, and frame 80 (x = 2.0) is clear
    assert outcome_from_trace(make_trace(xy, same_frame, goal=goal)) == "collision_pedestrian"
    wall = np.array([[2.025, 0.25, 2.5, 0.25]])
    assert outcome_from_trace(make_trace(xy, walls=wall, goal=goal)) == "collision_wall"


def test_frame_zero_is_not_checked():
    xy = np.zeros((3, 2))
    xy[1:] = [5.0, 5.0]
    ped = np.zeros((3, 1, 2))  # on top of the robot at t = 0 only
    ped[1:] = [-5.0, -5.0]
    trace = make_trace(xy, ped, goal=(5.0, 5.0))
    assert outcome_from_trace(trace) == "success"


def test_timeout_at_the_accumulated_time_limit():
    t = np.cumsum(np.r_[0.0, np.full(40, DT)])  # accumulated as the world does: t[-1] is 1.0 up to rounding
    trace = make_trace(np.zeros((41, 2)), t=t, time_limit=1.0)
    assert outcome_from_trace(trace) == "timeout"
    with pytest.raises(DataError):
        outcome_from_trace(make_trace(np.zeros((40, 2)), t=t[:40], time_limit=1.0))


def reference_outcome(trace: Trace) -> str | None:
    """The rules as a plain loop: frame by frame, pedestrian, wall, goal, time."""
    for i in range(1, len(trace.t)):
        x, y = trace.robot[i, :2]
        for p in range(trace.peds.shape[1]):
            if trace.ped_valid[i, p] and math.dist((x, y), trace.peds[i, p]) < trace.ped_collision_distance:
                return "collision_pedestrian"
        for x1, y1, x2, y2 in trace.walls:
            dx, dy = x2 - x1, y2 - y1
            s = 0.0 if dx == dy == 0 else min(1.0, max(0.0, ((x - x1) * dx + (y - y1) * dy) / (dx * dx + dy * dy)))
            if math.dist((x, y), (x1 + s * dx, y1 + s * dy)) < trace.robot_radius:
                return "collision_wall"
        if math.dist((x, y), trace.goal) < trace.goal_radius:
            return "success"
        if trace.t[i] >= trace.time_limit - 1e-9:
            return "timeout"
    return None


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_peds=st.integers(0, 4), n_walls=st.integers(0, 3))
def test_outcome_matches_a_plain_loop(seed, n_peds, n_walls):
    rng = np.random.default_rng(seed)
    T = 60
    xy = np.cumsum(rng.normal(0, 0.1, (T, 2)), axis=0)
    peds = rng.uniform(-3, 3, (1, n_peds, 2)) + np.cumsum(rng.normal(0, 0.1, (T, n_peds, 2)), axis=0)
    trace = make_trace(xy, peds, rng.random((T, n_peds)) < 0.8, walls=rng.uniform(-3, 3, (n_walls, 4)),
                       goal=rng.uniform(-3, 3, 2), time_limit=(T - 1) * DT)
    assert outcome_from_trace(trace) == reference_outcome(trace)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_segment_distances_match_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5, 5, (7, 2))
    walls = rng.uniform(-5, 5, (5, 4))
    walls[0, 2:] = walls[0, :2]  # a degenerate segment is a point
    s = np.linspace(0, 1, 4001)
    samples = walls[:, None, :2] + s[None, :, None] * (walls[:, None, 2:] - walls[:, None, :2])  # (W, S, 2)
    dense = np.linalg.norm(points[:, None, None] - samples[None], axis=-1).min(axis=2)  # (T, W)
    got = segment_distances(points, walls)
    assert got.shape == (7, 5)
    assert np.all(got <= dense + 1e-12)
    assert np.allclose(got, dense, atol=15 / 4000)


# --- storage -------------------------------------------------------------------------------------------
def test_save_load_roundtrip_is_exact_and_atomic(tmp_path):
    rng = np.random.default_rng(0)
    trace = make_trace(line(30), rng.normal(size=(30, 3, 2)), rng.random((30, 3)) < 0.5, walls=rng.normal(size=(2, 4)),
                       outcome="collision_wall", global_path=rng.normal(size=(5, 2)), plan_t=np.arange(3) * 0.1,
                       plan_waypoints=rng.normal(size=(3, 50, 2)), plan_candidates=rng.normal(size=(3, 4, 50, 2)),
                       plan_candidates_mask=rng.random((3, 4)) < 0.5, plan_safe=[True, False, True],
                       plan_ms=[1.0, 2.0, 3.0], plan_tier=["margin", "evade-stop", ""])
    path = trace.save(tmp_path / "traces" / "episode_0000.npz")
    assert sorted(p.name for p in path.parent.iterdir()) == ["episode_0000.npz"]  # no temporary file left
    back = Trace.load(path)
    assert back.outcome == "collision_wall"
    for name, value in vars(trace).items():
        np.testing.assert_array_equal(getattr(back, name), value, err_msg=name)


def test_from_frames_stacks_world_records():
    frames = [{"t": 0.025 * i, "robot": np.array([i, 0.0, 0.1]), "peds": np.full((2, 2), i, float),
               "ped_valid": np.array([True, i % 2 == 0])} for i in range(4)]
    trace = Trace.from_frames(frames, walls=np.zeros((0, 4)), goal=np.zeros(2), robot_radius=0.3,
                              ped_collision_distance=0.5, goal_radius=1.0, time_limit=10.0, outcome="success",
                              shortest_path_length=3.0)
    assert trace.peds.shape == (4, 2, 2) and trace.ped_valid.tolist()[1] == [True, False]
    np.testing.assert_allclose(trace.robot[:, 0], [0, 1, 2, 3])


@pytest.mark.parametrize("change, field", [
    ({"robot": np.zeros((5, 2))}, "robot"),
    ({"ped_valid": np.zeros((5, 2), bool)}, "ped_valid"),
    ({"goal": np.zeros(3)}, "goal"),
    ({"outcome": "crashed"}, "outcome"),
    ({"t": np.array([0.0, 0.1, 0.1, 0.2, 0.3])}, "t"),
    ({"plan_ms": np.zeros(1)}, "plan_ms"),
])
def test_malformed_fields_are_named(change, field):
    good = dict(vars(make_trace(line(5))))
    with pytest.raises(DataError, match=field):
        Trace(**{**good, **change})


def test_a_trace_written_before_plan_tier_loads_with_empty_tiers(tmp_path):
    trace = make_trace(line(5), plan_t=[0.0, 0.1], plan_waypoints=np.zeros((2, 5, 2)),
                       plan_candidates=np.zeros((2, 0, 5, 2)), plan_candidates_mask=np.zeros((2, 0), bool),
                       plan_safe=[True, True], plan_ms=[1.0, 2.0])
    old = {name: value for name, value in vars(trace).items() if name != "plan_tier"}
    np.savez(tmp_path / "old.npz", **old)
    assert Trace.load(tmp_path / "old.npz").plan_tier.tolist() == ["", ""]


def test_load_rejects_garbage_and_missing_fields(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="bad.npz"):
        Trace.load(bad)
    partial = tmp_path / "partial.npz"
    np.savez(partial, t=np.zeros(1))
    with pytest.raises(DataError, match="robot"):
        Trace.load(partial)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), frames=st.integers(1, 12))
def test_frames_whose_crowd_changes_are_placed_by_pedestrian_id(seed, frames):
    """Trace.from_frames against a plain loop: rows come and go (sources, sinks, compaction), ids never repeat."""
    rng = np.random.default_rng(seed)
    records, alive, next_id = [], list(range(int(rng.integers(0, 4)))), None
    next_id = len(alive)
    for k in range(frames):
        alive = [i for i in alive if rng.random() > 0.2]  # some leave (their rows are dropped)
        born = int(rng.integers(0, 3))
        alive += list(range(next_id, next_id + born))
        next_id += born
        ids = np.array(alive, dtype=np.int64)
        records.append({"t": k * DT, "robot": np.zeros(3), "peds": rng.normal(size=(len(ids), 2)),
                        "ped_valid": rng.random(len(ids)) < 0.8, "ped_ids": ids})
    trace = Trace.from_frames(records, walls=np.zeros((0, 4)), goal=np.zeros(2), robot_radius=0.3,
                              ped_collision_distance=0.5, goal_radius=1.0, time_limit=100.0, outcome="timeout",
                              shortest_path_length=0.0)
    width = max([int(r["ped_ids"].max()) + 1 for r in records if len(r["ped_ids"])], default=0)
    assert trace.peds.shape == (frames, width, 2) and trace.ped_valid.shape == (frames, width)
    for k, r in enumerate(records):
        for row, pid in enumerate(r["ped_ids"]):
            assert np.array_equal(trace.peds[k, pid], r["peds"][row]) and trace.ped_valid[k, pid] == r["ped_valid"][row]
        for pid in set(range(width)) - set(r["ped_ids"].tolist()):
            assert not trace.ped_valid[k, pid] and np.all(trace.peds[k, pid] == 0)
