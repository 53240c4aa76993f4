"""Episode metrics computed from a trace alone (crowdfm.eval.trace), and the run summary.

Frames are the simulator's substeps. Interval i runs from frame i to frame i + 1 (dt_i = t[i+1] - t[i]); its
speed is the straight-line displacement over dt_i, and a per-frame condition (a human too close, not at the
goal) is judged at the interval's end frame, so interval i counts with the state the substep produced.
"""

from __future__ import annotations

import numpy as np

from crowdfm.errors import DataError
from crowdfm.eval.stats import mean_or_none, wilson_interval
from crowdfm.eval.trace import OUTCOMES, Trace, ped_distances

PERSONAL_SPACE = 0.45
"""m of free space between robot and human below which personal space counts as violated (Hall's intimate zone)"""
STALL_SPEED = 0.05
"""m/s below which the robot counts as stalled"""


def _steps(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """dt (T-1,) and displacement length (T-1,) of each interval."""
    return np.diff(trace.t), np.linalg.norm(np.diff(trace.robot[:, :2], axis=0), axis=1)


def duration(trace: Trace) -> float:
    """Episode time, s: last frame time minus first."""
    return float(trace.t[-1] - trace.t[0])


def path_length(trace: Trace) -> float:
    """Length of the robot's polyline through the frames' positions, m."""
    return float(np.sum(_steps(trace)[1]))


def mean_speed(trace: Trace) -> float:
    """path_length / duration, m/s (0 for a single-frame trace)."""
    time = duration(trace)
    return path_length(trace) / time if time > 0 else 0.0


def min_ped_distance(trace: Trace) -> float | None:
    """Smallest robot-pedestrian centre distance over all frames, m; None when no pedestrian was ever valid."""
    d = float(np.min(ped_distances(trace), initial=np.inf))
    return d if np.isfinite(d) else None


def personal_space_violation(trace: Trace, personal_space: float = PERSONAL_SPACE) -> float:
    """Fraction of the episode time during which some human is within `personal_space` of the robot.

    Distance here is the free space between the bodies: centre distance minus ``ped_collision_distance`` (the
    centre distance at which the collision rule says the bodies touch). A centre distance of 0.45 m would itself
    be a collision, so the personal space has to be measured from contact.
    """
    dt, _ = _steps(trace)
    if dt.sum() == 0:
        return 0.0
    gap = np.min(ped_distances(trace), axis=1, initial=np.inf) - trace.ped_collision_distance  # (T,)
    return float(np.sum(dt * (gap[1:] < personal_space)) / dt.sum())


def stalled_time(trace: Trace, stall_speed: float = STALL_SPEED) -> float:
    """Seconds spent in intervals slower than `stall_speed` that end farther than goal_radius from the goal."""
    dt, step = _steps(trace)
    away = np.linalg.norm(trace.robot[1:, :2] - trace.goal, axis=1) >= trace.goal_radius
    return float(np.sum(dt * ((step / dt < stall_speed) & away)))


def jerk(trace: Trace) -> float | None:
    """Mean norm of the third finite difference of the robot position, m/s^3; None with fewer than 4 frames.

    j_i = (p[i+3] - 3 p[i+2] + 3 p[i+1] - p[i]) / h^3 over the uniform frame spacing h, and the metric is
    mean_i ||j_i||. For piecewise-constant acceleration (a unicycle under a_max) it is about the total variation
    of the acceleration divided by the duration, nearly independent of h.
    """
    if len(trace.t) < 4:
        return None
    dt = np.diff(trace.t)
    h = float(np.mean(dt))
    if not np.allclose(dt, h, rtol=1e-6, atol=1e-9):
        raise DataError(f"jerk needs uniformly spaced frames, got spacings from {dt.min()} to {dt.max()} s")
    p = trace.robot[:, :2]
    third = p[3:] - 3 * p[2:-1] + 3 * p[1:-2] - p[:-3]  # (T-3, 2)
    return float(np.mean(np.linalg.norm(third, axis=1)) / h**3)


def spl(trace: Trace) -> float:
    """Success weighted by path length: success * shortest / max(shortest, actual)."""
    if trace.outcome != "success":
        return 0.0
    longest = max(trace.shortest_path_length, path_length(trace))
    return trace.shortest_path_length / longest if longest > 0 else 1.0


def plan_ms_median(trace: Trace) -> float | None:
    """Median wall time of the plan() calls, ms; None when the trace has no planning cycles."""
    return float(np.median(trace.plan_ms)) if len(trace.plan_ms) else None


def episode_metrics(trace: Trace) -> dict:
    """The per-episode entries of results.json (all but "episode" and "seed")."""
    return {
        "outcome": trace.outcome,
        "time": duration(trace),
        "path_length": path_length(trace),
        "mean_speed": mean_speed(trace),
        "min_ped_distance": min_ped_distance(trace),
        "personal_space_violation": personal_space_violation(trace),
        "stalled_time": stalled_time(trace),
        "jerk": jerk(trace),
        "spl": spl(trace),
        "plan_ms_median": plan_ms_median(trace),
    }


def summarize(episodes: list[dict]) -> dict:
    """The "summary" of results.json. Rates over all episodes; path_length, time and mean_speed averaged over
    the successful ones (the paper's convention; None when there are none); Wilson 95 % interval on success."""
    n = len(episodes)
    counts = {name: sum(e["outcome"] == name for e in episodes) for name in OUTCOMES}
    wins = [e for e in episodes if e["outcome"] == "success"]

    def rate(k: int) -> float | None:
        return k / n if n else None

    return {
        "episodes": n,
        "success_rate": rate(counts["success"]),
        "success_ci95": list(wilson_interval(counts["success"], n)),
        "collision_rate": rate(counts["collision_pedestrian"] + counts["collision_wall"]),
        "timeout_rate": rate(counts["timeout"]),
        "path_length": mean_or_none(e["path_length"] for e in wins),
        "time": mean_or_none(e["time"] for e in wins),
        "mean_speed": mean_or_none(e["mean_speed"] for e in wins),
    }
