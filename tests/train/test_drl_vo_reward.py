"""DRL-VO's reward terms one by one, and the VO heading on closed-form cases and against a scalar loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.train import drl_vo_reward as rw

GRID = np.linspace(-np.pi, np.pi, 721)[:-1]
"""720 headings 0.5 degrees apart, 0 among them, symmetric but for -pi"""


def test_goal_term():
    assert rw.goal_reward(0.2, 0.5, reached=True, timed_out=True) == 20.0
    assert rw.goal_reward(3.0, 3.5, reached=False, timed_out=True) == -20.0
    assert rw.goal_reward(3.0, 3.5, reached=False, timed_out=False) == pytest.approx(3.2 * 0.5)
    assert rw.goal_reward(3.5, 3.0, reached=False, timed_out=False) == pytest.approx(-3.2 * 0.5)


def test_progress_compares_with_the_distance_ten_steps_back():
    p = rw.Progress()
    p.start(5.0)
    before = [p.step(5.0 - 0.1 * (k + 1)) for k in range(15)]
    assert before[:10] == [5.0] * 10  # the start distance for the first 10 steps
    assert before[10:] == pytest.approx([5.0 - 0.1 * (k + 1) for k in range(5)])
    p.start(2.0)  # a new episode forgets the last one
    assert p.step(1.9) == 2.0


def test_collision_term():
    scan = np.full(720, 5.0)
    assert rw.collision_reward(scan) == 0.0
    scan[100] = 0.25
    assert rw.collision_reward(scan) == -20.0 and rw.is_bump(scan)
    scan[100] = 0.5
    assert rw.collision_reward(scan) == pytest.approx(-0.2 * 0.4) and not rw.is_bump(scan)
    scan[100] = 0.01  # below DRL-VO's 0.02: not a bump, the near-obstacle penalty
    assert rw.collision_reward(scan) == pytest.approx(-0.2 * 0.89)
    assert rw.collision_reward(np.zeros(720)) == 0.0  # no returns at all
    zeros_and_far = np.zeros(720)
    zeros_and_far[3] = 2.0
    assert rw.collision_reward(zeros_and_far) == 0.0 and rw.scan_minimum(zeros_and_far) == 2.0  # zeros ignored
    assert rw.collision_reward(np.full(720, 5.0), contact=True) == -20.0


def test_rotation_term():
    assert rw.rotation_reward(1.5) == pytest.approx(-0.15)
    assert rw.rotation_reward(-1.2) == pytest.approx(-0.12)
    assert rw.rotation_reward(1.0) == 0.0 and rw.rotation_reward(-0.3) == 0.0


def test_vo_term():
    assert rw.vo_reward(0.0) == pytest.approx(0.6 * np.pi / 6)
    assert rw.vo_reward(-np.pi / 2) == pytest.approx(0.6 * (np.pi / 6 - np.pi / 2))


# ------------------------------------------------------------------------------------------------ VO heading
def test_a_standing_pedestrian_ahead_blocks_the_cone_of_its_closed_form_half_angle():
    people = np.array([[3.0, 0.0, 0.0, 0.0]])
    blocked = rw.blocked_headings(GRID, people, speed=1.0)
    half = math.asin(0.9 / 3.0)  # = atan2(0.9, sqrt(9 - 0.81))
    np.testing.assert_array_equal(blocked, np.abs(GRID) <= half)
    theta = rw.vo_heading(np.array([2.0, 0.0]), people, 1.0, GRID)
    step = GRID[1] - GRID[0]
    assert abs(theta) == pytest.approx(math.ceil(half / step) * step)  # the nearest free heading beside the cone


def test_a_pedestrian_walking_at_a_standing_robot_blocks_every_heading():
    people = np.array([[3.0, 0.0, -1.0, 0.0]])  # relative velocity (1, 0): straight into its cone
    assert rw.blocked_headings(GRID, people, speed=0.0).all()
    assert rw.vo_heading(np.array([2.0, 0.0]), people, 0.0, GRID) == pytest.approx(np.pi / 2)


def test_the_cone_test_is_wrapped_across_pi():
    people = np.array([[-3.0, 1e-6, 0.0, 0.0]])  # right behind, bearing just below +pi
    assert rw.blocked_headings(np.array([-np.pi + 0.01, np.pi - 0.01]), people, 1.0).all()  # DRL-VO: the first free


def test_the_closest_heading_is_found_across_pi():
    goal = np.array([-1.0, -1e-3])  # subgoal behind, just below -pi... +pi
    theta = rw.vo_heading(goal, np.array([[30.0, 0.0, 0.0, 0.0]]), 1.0, np.array([-np.pi + 0.05, 3.0, 0.5]))
    assert theta == pytest.approx(-np.pi + 0.05)  # unwrapped (theta - goal)^2 would pick 3.0


def test_a_pedestrian_inside_the_radius_blocks_everything_not_nothing():
    people = np.array([[0.5, 0.0, 0.0, 0.0]])  # DRL-VO: sqrt(0.25 - 0.81) = NaN, every heading "free"
    assert rw.blocked_headings(GRID, people, 1.0).all()
    assert rw.vo_heading(np.array([2.0, 0.0]), people, 1.0, GRID) == pytest.approx(np.pi / 2)


def test_no_people_and_far_people():
    goal = np.array([1.0, 1.0])
    assert rw.vo_heading(goal, np.zeros((0, 4)), 1.0, GRID) == pytest.approx(np.pi / 4)
    far = np.array([[7.5, 0.0, -1.0, 0.0]])  # beyond 7 m: ignored, every heading free
    assert not rw.blocked_headings(GRID, far, 0.5).any()
    assert rw.vo_heading(goal, far, 0.5, GRID) == pytest.approx(np.pi / 4)


def test_zero_relative_velocity_blocks_nothing():
    assert not rw.blocked_headings(GRID, np.array([[2.0, 0.0, 0.0, 0.0]]), 0.0).any()


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _slow_vo_heading(goal, people, v, headings) -> float:
    """DRL-VO's `_theta_reward` loop, scalar, with the fixes (wrapping, inside the radius, zero relative speed)."""
    goal_angle = math.atan2(goal[1], goal[0])
    if len(people) == 0:
        return goal_angle
    best, best_diff = math.pi / 2, math.inf
    for theta in headings:
        free = True
        for px, py, vx, vy in people:
            d = math.hypot(px, py)
            if d > 7:
                continue
            if d <= 0.9:
                free = False
                break
            half = math.atan2(0.9, math.sqrt(d * d - 0.81))
            rx, ry = v * math.cos(theta) - vx, v * math.sin(theta) - vy
            if math.hypot(rx, ry) > 1e-9 and abs(_wrap(math.atan2(ry, rx) - math.atan2(py, px))) <= half:
                free = False
                break
        if free and abs(_wrap(theta - goal_angle)) < best_diff:
            best, best_diff = theta, abs(_wrap(theta - goal_angle))
    return best


@settings(max_examples=80, deadline=None, derandomize=True, database=None)
@given(st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
                max_size=6),
       st.floats(0, 1.0), st.tuples(st.floats(-3, 3), st.floats(-3, 3)).filter(lambda g: math.hypot(*g) > 0.1),
       st.integers(0, 2**31 - 1))
def test_vo_heading_matches_the_scalar_loop(people, speed, goal, seed):
    headings = np.random.default_rng(seed).uniform(-np.pi, np.pi, 60)
    people = np.array(people, float).reshape(-1, 4)
    got = rw.vo_heading(np.array(goal), people, speed, headings)
    want = _slow_vo_heading(goal, people, speed, headings)
    assert got == pytest.approx(want, abs=1e-9)
