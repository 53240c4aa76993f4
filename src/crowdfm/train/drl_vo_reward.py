"""DRL-VO's reward (`drl_nav_env.py::_compute_reward`): r = r_goal + r_collision + r_rotation + r_vo, term by term.

- r_goal: +20 at the goal (0.3 m), -20 at the 512-step timeout, else 3.2 (d_{t-10} - d_t), the distance to the goal
  against the one 10 steps earlier (`Progress`, a ring buffer started at the episode's first distance).
- r_collision on the latest central scan (720 beams, metres, 0 = no return, ignored): its minimum m; -20 when
  0.02 <= m <= 0.3 (a bump) or when the world reports a contact, else -0.2 (0.9 - m) when m < 0.9, else 0.
- r_rotation: -0.1 |omega| when |omega| > 1 rad/s (omega: the robot's measured turn rate).
- r_vo = 0.6 (pi/6 - |theta_d|), theta_d = `vo_heading`: among 60 headings drawn from U(-pi, pi), the free one
  closest to the subgoal's direction; a heading theta is blocked by a pedestrian within 7 m when the relative
  velocity (v cos theta - vx, v sin theta - vy) points into its velocity obstacle, the cone from the robot
  around the bearing to it with half-angle asin(0.9 / d) (radius 3 x 0.3 m); every heading blocked: pi / 2;
  nobody tracked at all: the subgoal's direction.

Bugs of the public code, fixed here: (1) no angle wrapping: the cone test compared atan2 outputs across the +-pi
seam and the "closest to the subgoal" difference was not wrapped; here both are wrapped to [-pi, pi); (2) a
pedestrian closer than 0.9 m gave sqrt(d^2 - 0.81) = NaN, and the NaN comparison counted the heading as free:
here such a pedestrian blocks every heading (the robot is already inside its obstacle); (3) the bump counter was
never reset between episodes (`DrlVoEnv` resets it). Also: a zero relative velocity (a robot standing beside a
standing pedestrian) blocks nothing (its atan2(0, 0) = 0 blocked whatever lay dead ahead).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from crowdfm.planning.baselines.common import wrap_angle

R_ARRIVAL = 20.0
R_WAYPOINT = 3.2
R_COLLISION = -20.0
R_SCAN = -0.2
R_ANGLE = 0.6
R_ROTATION = -0.1
ANGLE_THRESH = np.pi / 6
OMEGA_THRESH = 1.0
GOAL_RADIUS = 0.3
ROBOT_RADIUS = 0.3
SCAN_MARGIN = 3 * ROBOT_RADIUS
"""0.9 m: the scan penalty starts here, and the velocity obstacles' radius"""
BUMP_MIN = 0.02
DIST_NUM = 10
VO_RANGE = 7.0
VO_HEADINGS = 60
MAX_STEPS = 512


class Progress:
    """The distance to the goal 10 steps back: `start(d0)` at reset, then `step(d)` -> d_{t-10} (the starting
    distance for the first 10 steps), storing d."""

    def __init__(self, lag: int = DIST_NUM):
        self.lag = lag
        self._past: deque[float] = deque(maxlen=lag)

    def start(self, distance: float) -> None:
        self._past = deque([float(distance)] * self.lag, maxlen=self.lag)

    def step(self, distance: float) -> float:
        before = self._past[0]
        self._past.append(float(distance))
        return before


def goal_reward(distance: float, distance_before: float, reached: bool, timed_out: bool) -> float:
    """+20 when reached, -20 when timed out (and not reached), else 3.2 (distance_before - distance)."""
    if reached:
        return R_ARRIVAL
    if timed_out:
        return -R_ARRIVAL
    return R_WAYPOINT * (distance_before - distance)


def scan_minimum(scan: np.ndarray) -> float | None:
    """The nearest nonzero reading of a central scan (0 = no return), or None when every beam reads 0."""
    scan = np.asarray(scan, np.float64)
    hits = scan[scan != 0]
    return float(hits.min()) if hits.size else None


def is_bump(scan: np.ndarray) -> bool:
    """DRL-VO's bump: the scan's nearest nonzero reading within [0.02, 0.3] m."""
    m = scan_minimum(scan)
    return m is not None and BUMP_MIN <= m <= ROBOT_RADIUS


def collision_reward(scan: np.ndarray, contact: bool = False) -> float:
    """-20 on a bump or a contact the world reports, -0.2 (0.9 - m) when m < 0.9, else 0."""
    if contact or is_bump(scan):
        return R_COLLISION
    m = scan_minimum(scan)
    if m is not None and m < SCAN_MARGIN:
        return R_SCAN * (SCAN_MARGIN - m)
    return 0.0


def rotation_reward(omega: float) -> float:
    """-0.1 |omega| when |omega| > 1 rad/s, else 0."""
    return R_ROTATION * abs(omega) if abs(omega) > OMEGA_THRESH else 0.0


def blocked_headings(headings: np.ndarray, people: np.ndarray, speed: float) -> np.ndarray:
    """(H,) bool: heading theta (H,) is inside the velocity obstacle of some pedestrian of `people` (P, 4) (ego
    frame x, y, vx, vy) within VO_RANGE, for a robot moving at `speed` along theta."""
    headings = np.asarray(headings, np.float64)
    people = np.asarray(people, np.float64).reshape(-1, 4)
    dist = np.hypot(people[:, 0], people[:, 1])
    near = people[dist <= VO_RANGE]
    d = dist[dist <= VO_RANGE]
    if len(near) == 0:
        return np.zeros(len(headings), bool)
    bearing = np.arctan2(near[:, 1], near[:, 0])  # (P,)
    inside = d <= SCAN_MARGIN  # the robot is already inside this obstacle: every heading blocked
    half = np.arcsin(np.minimum(SCAN_MARGIN / np.maximum(d, 1e-12), 1.0))  # (P,) = atan2(0.9, sqrt(d^2 - 0.81))
    rel_x = speed * np.cos(headings)[:, None] - near[:, 2]  # (H, P)
    rel_y = speed * np.sin(headings)[:, None] - near[:, 3]
    moving = np.hypot(rel_x, rel_y) > 1e-9
    into = np.abs(wrap_angle(np.arctan2(rel_y, rel_x) - bearing)) <= half
    return np.any(inside | (moving & into), axis=1)


def vo_heading(subgoal: np.ndarray, people: np.ndarray, speed: float, headings: np.ndarray) -> float:
    """theta_d: the free heading among `headings` (H,) closest (wrapped) to the subgoal's direction; pi / 2 when
    every one is blocked; the subgoal's direction when `people` is empty."""
    goal_angle = float(np.arctan2(subgoal[1], subgoal[0]))
    if len(np.asarray(people).reshape(-1, 4)) == 0:
        return goal_angle
    headings = np.asarray(headings, np.float64)
    free = ~blocked_headings(headings, people, speed)
    if not free.any():
        return float(np.pi / 2)
    candidates = headings[free]
    return float(candidates[np.argmin(np.abs(wrap_angle(candidates - goal_angle)))])


def vo_reward(theta_d: float) -> float:
    """0.6 (pi/6 - |theta_d|)."""
    return R_ANGLE * (ANGLE_THRESH - abs(theta_d))
