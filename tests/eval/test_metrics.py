"""Episode metrics on hand-made traces with known answers, against plain loops, and the run summary."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from crowdfm.errors import CrowdFMError, DataError
from crowdfm.eval import metrics
from crowdfm.eval.stats import mcnemar_exact, mean_or_none, median_or_none, paired_mcnemar, wilson_interval
from crowdfm.eval.trace import Trace

DT = 0.025


def make_trace(xy, peds=None, valid=None, goal=(100.0, 100.0), outcome="timeout", shortest=1.0, t=None, **kw):
    """A trace with the robot at positions xy (T, 2), frames DT apart from t = 0."""
    xy = np.asarray(xy, float)
    T = len(xy)
    peds = np.zeros((T, 0, 2)) if peds is None else np.asarray(peds, float)
    valid = np.ones(peds.shape[:2], bool) if valid is None else valid
    return Trace(t=np.arange(T) * DT if t is None else t, robot=np.c_[xy, np.zeros(T)], peds=peds, ped_valid=valid,
                 walls=np.zeros((0, 4)), goal=np.asarray(goal, float), robot_radius=0.3, ped_collision_distance=0.5,
                 goal_radius=1.0, time_limit=1000.0, outcome=outcome, shortest_path_length=shortest, **kw)


def test_straight_line_at_constant_speed():
    n = 201  # 5 s
    trace = make_trace(np.c_[np.arange(n) * DT * 0.8, np.zeros(n)])
    assert metrics.duration(trace) == pytest.approx(5.0)
    assert metrics.path_length(trace) == pytest.approx(4.0)
    assert metrics.mean_speed(trace) == pytest.approx(0.8)
    assert metrics.jerk(trace) == pytest.approx(0.0, abs=1e-6)
    assert metrics.stalled_time(trace) == 0.0
    assert metrics.min_ped_distance(trace) is None


def test_circle_jerk_and_length_have_closed_forms():
    r, w, n = 2.0, 0.5, 401  # 10 s on a circle
    t = np.arange(n) * DT
    trace = make_trace(r * np.c_[np.cos(w * t), np.sin(w * t)])
    assert metrics.path_length(trace) == pytest.approx((n - 1) * 2 * r * math.sin(w * DT / 2))  # sum of chords
    assert metrics.jerk(trace) == pytest.approx(r * w**3, rel=1e-3)  # |d3x/dt3| = r w^3 on a circle


def test_jerk_of_an_acceleration_step_is_its_size_over_the_windows():
    # x = t^2 / 2 up to t = 1 s, then constant speed: the acceleration drops by 1 m/s^2 once.
    n = 121
    t = np.arange(n) * DT
    x = np.where(t <= 1.0, t**2 / 2, 0.5 + (t - 1.0))
    trace = make_trace(np.c_[x, np.zeros(n)])
    # third differences all have one sign and telescope: sum = h^2 * (a_end - a_start)
    assert metrics.jerk(trace) == pytest.approx(1.0 / (DT * (n - 3)), rel=1e-6)
    assert metrics.jerk(make_trace(np.c_[t**2 / 2, np.zeros(n)])) == pytest.approx(0.0, abs=1e-6)
    assert metrics.jerk(make_trace(np.zeros((3, 2)))) is None


def test_jerk_needs_uniform_frames():
    trace = make_trace(np.zeros((5, 2)), t=np.array([0, 0.025, 0.05, 0.1, 0.125]))
    with pytest.raises(DataError, match="uniform"):
        metrics.jerk(trace)


def test_stalled_time_counts_slow_intervals_away_from_the_goal():
    still = np.zeros((81, 2))  # 2 s still at the origin
    move = np.c_[np.arange(1, 121) * DT, np.zeros(120)]  # 3 s at 1 m/s
    trace = make_trace(np.r_[still, move])
    assert metrics.stalled_time(trace) == pytest.approx(2.0)
    at_goal = make_trace(np.r_[still, move], goal=(0.5, 0.0))  # the still part is inside the goal radius
    assert metrics.stalled_time(at_goal) == 0.0
    creeping = make_trace(np.c_[np.arange(41) * DT * 0.04, np.zeros(41)])  # 0.04 m/s < 0.05
    assert metrics.stalled_time(creeping) == pytest.approx(1.0)


def test_pedestrian_distance_and_personal_space():
    n = 81  # 2 s, robot still at the origin
    peds = np.zeros((n, 2, 2))
    peds[:, 0] = [0.9, 0.0]  # free space 0.9 - 0.5 = 0.4 < 0.45: inside personal space
    peds[41:, 0] = [5.0, 0.0]  # leaves after frame 40: intervals 0..39 end inside, 40 of 80
    peds[:, 1] = [0.0, 0.6]  # closer, but never valid
    valid = np.ones((n, 2), bool)
    valid[:, 1] = False
    trace = make_trace(np.zeros((n, 2)), peds, valid)
    assert metrics.min_ped_distance(trace) == pytest.approx(0.9)
    assert metrics.personal_space_violation(trace) == pytest.approx(40 / 80)
    peds[:41, 0] = [0.96, 0.0]  # free space 0.46: outside
    assert metrics.personal_space_violation(make_trace(np.zeros((n, 2)), peds, valid)) == 0.0


def test_spl():
    xy = np.c_[np.arange(401) * DT, np.zeros(401)]  # 10 m
    assert metrics.spl(make_trace(xy, outcome="success", shortest=8.0)) == pytest.approx(0.8)
    assert metrics.spl(make_trace(xy, outcome="success", shortest=12.0)) == 1.0  # stopped early in the goal radius
    assert metrics.spl(make_trace(xy, outcome="collision_pedestrian", shortest=8.0)) == 0.0


def test_plan_ms_median_and_episode_metrics_keys():
    kw = dict(plan_t=[0.0, 0.1, 0.2], plan_waypoints=np.zeros((3, 5, 2)), plan_candidates=np.zeros((3, 0, 5, 2)),
              plan_candidates_mask=np.zeros((3, 0), bool), plan_safe=[True] * 3, plan_ms=[5.0, 1.0, 3.0])
    trace = make_trace(np.zeros((9, 2)), **kw)
    assert metrics.plan_ms_median(trace) == 3.0
    assert metrics.plan_ms_median(make_trace(np.zeros((9, 2)))) is None
    assert metrics.plan_ms_p99(trace) == pytest.approx(3.0 + 0.98 * 2.0)  # linear between 3 and 5 at 99 %
    assert metrics.plan_ms_p99(make_trace(np.zeros((9, 2)))) is None
    assert list(metrics.episode_metrics(trace)) == [
        "outcome", "time", "path_length", "mean_speed", "min_ped_distance", "personal_space_violation",
        "stalled_time", "jerk", "spl", "plan_ms_median", "plan_ms_p99", "contact", "pedestrians", "tiers"]
    assert metrics.tier_counts(trace) is None  # no planner tiers recorded
    tiered = make_trace(np.zeros((9, 2)), **kw, plan_tier=["free", "evade-escape", "free"])
    assert metrics.tier_counts(tiered) == {"evade-escape": 1, "free": 2}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_peds=st.integers(0, 3))
def test_metrics_match_plain_loops(seed, n_peds):
    rng = np.random.default_rng(seed)
    T = int(rng.integers(4, 40))
    xy = np.cumsum(rng.normal(0, 0.002, (T, 2)) * rng.integers(0, 2, (T, 1)), axis=0)  # some still intervals
    peds = rng.uniform(-1.5, 1.5, (T, n_peds, 2))
    valid = rng.random((T, n_peds)) < 0.7
    trace = make_trace(xy, peds, valid, goal=rng.uniform(-0.05, 0.05, 2))
    length = stalled = inside = 0.0
    nearest = math.inf
    for i in range(T):
        for p in range(n_peds):
            if valid[i, p]:
                nearest = min(nearest, math.dist(xy[i], peds[i, p]))
    for i in range(T - 1):
        step = math.dist(xy[i], xy[i + 1])
        length += step
        if step / DT < 0.05 and math.dist(xy[i + 1], trace.goal) >= 1.0:
            stalled += DT
        gaps = [math.dist(xy[i + 1], peds[i + 1, p]) - 0.5 for p in range(n_peds) if valid[i + 1, p]]
        inside += DT * (min(gaps, default=math.inf) < 0.45)
    jerks = [math.hypot(*(xy[i + 3] - 3 * xy[i + 2] + 3 * xy[i + 1] - xy[i])) / DT**3 for i in range(T - 3)]
    assert metrics.path_length(trace) == pytest.approx(length)
    assert metrics.stalled_time(trace) == pytest.approx(stalled)
    assert metrics.personal_space_violation(trace) == pytest.approx(inside / ((T - 1) * DT))
    assert metrics.min_ped_distance(trace) == (None if nearest == math.inf else pytest.approx(nearest))
    assert metrics.jerk(trace) == pytest.approx(sum(jerks) / len(jerks))


# --- collisions by cause ---------------------------------------------------------------------------
def _line(start, velocity, n):
    """(n, 2) positions from `start` at constant `velocity`, DT apart."""
    return np.asarray(start, float) + np.arange(n)[:, None] * DT * np.asarray(velocity, float)


def _contact_frame(robot_xy, ped_xy):
    return int(np.argmax(np.linalg.norm(robot_xy - ped_xy, axis=1) < 0.5))


def test_contact_pedestrian_walking_into_a_standing_robot():
    n = 100
    robot, ped = np.zeros((n, 2)), _line([2.0, 0.1], [-1.0, 0.0], n)  # 1 m/s at the robot, slightly off-axis
    c = metrics.contact(make_trace(robot, ped[:, None], outcome="collision_pedestrian"))
    assert c["kind"] == "pedestrian" and c["pedestrian"] == 0 and c["standing_robot"] is True
    assert c["time"] == pytest.approx(_contact_frame(robot, ped) * DT) and c["distance"] < 0.5
    assert c["robot_speed"] == 0.0 and c["ped_speed"] == pytest.approx(1.0)
    assert c["robot_share"] == 0.0 and c["ped_share"] == 1.0
    u = ped[_contact_frame(robot, ped)] / np.linalg.norm(ped[_contact_frame(robot, ped)])
    assert c["closing_speed"] == pytest.approx(u[0] * 1.0)  # the part of 1 m/s along the line of centres


def test_contact_robot_driving_into_a_standing_pedestrian():
    n = 200
    robot, ped = _line([0.0, 0.0], [0.8, 0.0], n), np.tile([3.0, 0.0], (n, 1))
    c = metrics.contact(make_trace(robot, ped[:, None], outcome="collision_pedestrian"))
    assert c["kind"] == "pedestrian" and c["standing_robot"] is False
    assert c["robot_speed"] == pytest.approx(0.8) and c["ped_speed"] == 0.0
    assert (c["robot_share"], c["ped_share"]) == (1.0, 0.0)
    assert c["closing_speed"] == pytest.approx(0.8) and c["robot_approach"] == pytest.approx(0.8)


def test_contact_both_moving_and_a_robot_backing_away():
    n = 100
    robot, ped = _line([0.0, 0.0], [0.5, 0.0], n), _line([3.0, 0.0], [-1.5, 0.0], n)
    c = metrics.contact(make_trace(robot, ped[:, None], outcome="collision_pedestrian"))
    assert c["closing_speed"] == pytest.approx(2.0)
    assert (c["robot_share"], c["ped_share"]) == (pytest.approx(0.25), pytest.approx(0.75))
    assert c["standing_robot"] is False
    # the robot backs away at 0.2 m/s, the pedestrian comes at 1 m/s: all of the approach is the pedestrian's
    robot, ped = _line([0.0, 0.0], [-0.2, 0.0], n), _line([2.0, 0.0], [-1.0, 0.0], n)
    c = metrics.contact(make_trace(robot, ped[:, None], outcome="collision_pedestrian"))
    assert c["robot_approach"] == pytest.approx(-0.2) and c["closing_speed"] == pytest.approx(0.8)
    assert (c["robot_share"], c["ped_share"]) == (0.0, 1.0) and c["standing_robot"] is False
    # a pedestrian crossing sideways in front of the robot adds nothing to the closing speed
    robot, ped = _line([0.0, 0.0], [1.0, 0.0], n), _line([1.0, -1.0], [0.0, 1.0], n)
    c = metrics.contact(make_trace(robot, ped[:, None], outcome="collision_pedestrian"))
    k = _contact_frame(robot, ped)
    u = (ped[k] - robot[k]) / np.linalg.norm(ped[k] - robot[k])
    assert c["robot_approach"] == pytest.approx(u[0]) and c["ped_approach"] == pytest.approx(-u[1])


def test_contact_velocities_use_the_window_before_contact():
    """A robot at 1 m/s that stops dead 0.075 s before it is hit: over the last 0.1 s it moved 0.025 m
    (0.25 m/s, not standing); over the last 0.05 s it did not move (standing)."""
    n = 100
    ped = _line([2.0, 0.0], [-1.0, 0.0], n)
    k = _contact_frame(np.zeros((n, 2)), ped)
    robot = np.zeros((n, 2))
    robot[: k - 2, 0] = -np.arange(k - 2)[::-1] * DT  # 1 m/s, at x = 0 from frame k - 3 on
    trace = make_trace(robot, ped[:, None], outcome="collision_pedestrian")
    assert metrics.contact(trace)["robot_speed"] == pytest.approx(0.25)
    assert metrics.contact(trace)["standing_robot"] is False
    assert metrics.contact(trace, window=0.05)["standing_robot"] is True


def test_contact_with_a_wall_and_none_without_contact():
    n = 100
    robot = _line([0.0, 0.0], [1.0, 0.0], n)
    trace = make_trace(robot, outcome="collision_wall")
    trace.walls = np.array([[2.0, -1.0, 2.0, 1.0], [0.0, 5.0, 1.0, 5.0]])
    c = metrics.contact(trace)
    assert c["kind"] == "wall" and c["wall"] == 0 and c["distance"] < 0.3
    assert c["time"] == pytest.approx(int(np.argmax(2.0 - robot[:, 0] < 0.3)) * DT)
    assert c["robot_speed"] == pytest.approx(1.0) and c["robot_share"] == 1.0 and c["standing_robot"] is False
    assert c["ped_speed"] is None and c["ped_share"] is None and c["ped_approach"] is None
    assert c["closing_speed"] == pytest.approx(1.0)
    assert metrics.contact(make_trace(np.zeros((10, 2)), outcome="timeout")) is None
    # contact at frame 0 (the reset state) does not count, as in the outcome rules
    assert metrics.contact(make_trace(np.zeros((10, 2)), np.full((10, 1, 2), 5.0))) is None
    still = np.zeros((10, 1, 2))
    still[:] = [0.3, 0.0]
    assert metrics.contact(make_trace(np.zeros((10, 2)), still))["time"] == pytest.approx(DT)


def test_pedestrian_contact_wins_over_a_wall_in_the_same_frame():
    robot = np.zeros((5, 2))
    robot[4] = [1.85, 0.0]  # one frame inside both: 0.15 m from the wall, 0.35 m from the pedestrian
    trace = make_trace(robot, np.tile([2.2, 0.0], (5, 1, 1)), outcome="collision_pedestrian")
    trace.walls = np.array([[2.0, -1.0, 2.0, 1.0]])
    assert metrics.contact(trace)["kind"] == "pedestrian"


def test_collision_causes_sum_the_contacts():
    def row(kind, speed, share, standing):
        return {"outcome": f"collision_{kind}", "contact": {
            "kind": kind, "robot_speed": speed, "robot_share": share, "ped_share": None if kind == "wall" else
            (None if share is None else 1 - share), "standing_robot": standing}}

    rows = [row("pedestrian", 0.0, 0.0, True), row("pedestrian", 0.6, 0.8, False), row("pedestrian", 0.3, 0.5, False),
            row("wall", 0.5, 1.0, False), {"outcome": "success", "contact": None}, {"outcome": "timeout"}]
    assert metrics.collision_causes(rows) == {
        "pedestrian": 3, "wall": 1, "standing_robot": 1, "ped_dominated": 1, "robot_dominated": 1,
        "robot_speed_median": 0.3, "robot_share_mean": pytest.approx(1.3 / 3)}
    assert metrics.collision_causes([])["robot_speed_median"] is None


# --- summary and statistics --------------------------------------------------------------------------
def _episode(outcome, length, time):
    return {"outcome": outcome, "path_length": length, "time": time, "mean_speed": length / time}


def test_summary_rates_and_success_only_means():
    eps = [_episode("success", 10.0, 20.0), _episode("success", 14.0, 28.0), _episode("collision_wall", 3.0, 4.0),
           _episode("collision_pedestrian", 2.0, 5.0), _episode("timeout", 1.0, 150.0)]
    s = metrics.summarize(eps)
    assert s["episodes"] == 5
    assert (s["success_rate"], s["collision_rate"], s["timeout_rate"]) == (0.4, 0.4, 0.2)
    assert s["path_length"] == 12.0 and s["time"] == 24.0 and s["mean_speed"] == 0.5
    assert s["success_ci95"] == list(wilson_interval(2, 5))
    assert list(s) == ["episodes", "success_rate", "success_ci95", "collision_rate", "timeout_rate", "path_length",
                       "time", "mean_speed", "collisions"]
    none = metrics.summarize([_episode("timeout", 1.0, 150.0)])
    assert none["path_length"] is None and none["time"] is None and none["success_rate"] == 0.0
    empty = metrics.summarize([])
    assert empty["success_rate"] is None and empty["success_ci95"] == [0.0, 1.0]


@settings(max_examples=100, deadline=None)
@given(n=st.integers(1, 500), data=st.data())
def test_wilson_matches_scipy_and_brackets_the_estimate(n, data):
    k = data.draw(st.integers(0, n))
    lo, hi = wilson_interval(k, n)
    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert (lo, hi) == (pytest.approx(ref.low, abs=1e-12), pytest.approx(ref.high, abs=1e-12))
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    mirror = wilson_interval(n - k, n)
    assert (lo, hi) == (pytest.approx(1 - mirror[1]), pytest.approx(1 - mirror[0]))


def test_wilson_known_value_and_bad_input():
    # 8 of 10: centre (8 + 1.92) / 13.84, half-width 1.96 sqrt(1.6 + 0.96) / 13.84
    assert wilson_interval(8, 10) == (pytest.approx(0.4901624), pytest.approx(0.9433178))
    with pytest.raises(CrowdFMError, match="successes"):
        wilson_interval(11, 10)
    with pytest.raises(CrowdFMError, match="trials"):
        wilson_interval(0, -1)
    assert mean_or_none([None, 1.0, 3.0]) == 2.0 and mean_or_none([None]) is None


def test_mcnemar_exact_on_hand_computed_tables():
    # b = 12, c = 0: 2 * C(12, 0) / 2^12
    assert mcnemar_exact(12, 0) == 2 / 4096 == mcnemar_exact(0, 12)
    # b = 9, c = 7: 2 * (1 + 16 + 120 + 560 + 1820 + 4368 + 8008 + 11440) / 2^16 = 2 * 26333 / 65536
    assert mcnemar_exact(9, 7) == pytest.approx(52666 / 65536, abs=1e-15)
    # b = 7, c = 11: 2 * (1 + 18 + 153 + 816 + 3060 + 8568 + 18564 + 31824) / 2^18
    assert mcnemar_exact(7, 11) == pytest.approx(126008 / 262144, abs=1e-15)
    assert mcnemar_exact(2, 1) == 1.0 and mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(5, 5) == 1.0
    assert mcnemar_exact(1, 0) == 1.0 and mcnemar_exact(5, 0) == 2 / 32
    for bad in (-1, 1.5, True):
        with pytest.raises(CrowdFMError, match="only_a"):
            mcnemar_exact(bad, 1)


@settings(max_examples=60, deadline=None)
@given(b=st.integers(0, 300), c=st.integers(0, 300))
def test_mcnemar_matches_scipy_binomtest(b, c):
    expected = 1.0 if b + c == 0 else binomtest(b, b + c, 0.5).pvalue
    assert mcnemar_exact(b, c) == pytest.approx(expected, rel=1e-9, abs=1e-300)


def test_paired_mcnemar_pairs_by_seed():
    a = {1000: True, 1001: True, 1002: False, 1003: True, 1004: True}
    b = {1000: True, 1001: False, 1002: True, 1003: False, 1005: False}  # 1004 and 1005 unpaired
    assert paired_mcnemar(a, b) == {"pairs": 4, "only_a": 2, "only_b": 1, "p": 1.0}
    assert median_or_none([3.0, None, 1.0, 2.0, 10.0]) == 2.5 and median_or_none([]) is None
