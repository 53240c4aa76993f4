"""Episode metrics computed from a trace alone (crowdfm.eval.trace), and the run summary.

Frames are the simulator's substeps. Interval i runs from frame i to frame i + 1 (dt_i = t[i+1] - t[i]); its
speed is the straight-line displacement over dt_i, and a per-frame condition (a human too close, not at the
goal) is judged at the interval's end frame, so interval i counts with the state the substep produced.
"""

from __future__ import annotations

import numpy as np

from crowdfm.errors import DataError
from crowdfm.eval.stats import mean_or_none, median_or_none, wilson_interval
from crowdfm.eval.trace import OUTCOMES, Trace, ped_distances, segment_distances

PERSONAL_SPACE = 0.45
"""m of free space between robot and human below which personal space counts as violated (Hall's intimate zone)"""
STALL_SPEED = 0.05
"""m/s below which the robot counts as stalled"""
STANDING_SPEED = 0.1
"""m/s: a pedestrian contact with the robot slower than this is "pedestrian into a standing robot" """
CONTACT_WINDOW = 0.1
"""s: velocities at contact are the displacements over this last stretch before the contact frame (one control
step of four substeps), so that one substep's integration jitter does not decide the cause"""
DOMINANT_SHARE = 0.7
"""a party whose share of the closing speed is at least this "dominates" the contact (collision summaries)"""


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


def plan_ms_p99(trace: Trace) -> float | None:
    """99th percentile (linear interpolation) of the plan() wall times, ms; None without planning cycles."""
    return float(np.percentile(trace.plan_ms, 99)) if len(trace.plan_ms) else None


def _velocity(xy: np.ndarray, t: np.ndarray, frame: int, window: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(2,) mean velocity over the last `window` seconds before `frame` (fewer frames near the start, or since the
    pedestrian appeared: `valid` (T,) bool; zero when it appears at `frame`)."""
    first = int(np.searchsorted(t, t[frame] - window - 1e-9))
    first = min(first, frame - 1)
    if valid is not None:
        absent = np.flatnonzero(~valid[first:frame + 1])  # frames of the window without the pedestrian
        if len(absent):
            first += int(absent[-1]) + 1
            if first >= frame:
                return np.zeros(2)
    return (xy[frame] - xy[first]) / (t[frame] - t[first])


def contact(trace: Trace, window: float = CONTACT_WINDOW) -> dict | None:
    """The first contact of the episode and its cause, from the trace alone; None when nothing was touched.

    Contact is the first frame after frame 0 at which the collision rules of `crowdfm.eval.trace` hold (a valid
    pedestrian centre closer than ped_collision_distance: "pedestrian", checked first; a wall closer than
    robot_radius: "wall"). With u the unit vector from the robot to what it touched at that frame and v_r, v_p
    the robot's and the pedestrian's mean velocities over the last `window` seconds before it:

    - robot_speed |v_r|; ped_speed |v_p| (pedestrian contacts);
    - the approach of each party, robot_approach = v_r . u and ped_approach = -v_p . u (m/s, positive when it
      moves towards the other), and closing_speed = their sum (the rate at which the centre distance shrinks);
    - robot_share, ped_share: each party's positive approach over the sum of the positive approaches (they sum
      to 1; a party moving away has share 0); None when neither approaches. A wall does not move: robot_share is
      1 whenever the robot approaches it;
    - standing_robot: robot_speed < STANDING_SPEED (for a pedestrian contact, "pedestrian into a standing
      robot").

    The episode's outcome is not consulted: success and the outcome rules stay as they are, and a trace whose
    outcome is a collision has exactly this contact at its last frame.
    """
    pos = trace.robot[:, :2]  # (T, 2)
    d_ped = ped_distances(trace)  # (T, P)
    hit_ped = np.min(d_ped, axis=1, initial=np.inf) < trace.ped_collision_distance
    d_wall = segment_distances(pos, trace.walls) if len(trace.walls) else np.full((len(pos), 0), np.inf)
    hit_wall = np.min(d_wall, axis=1, initial=np.inf) < trace.robot_radius
    events = np.flatnonzero((hit_ped | hit_wall)[1:]) + 1
    if len(events) == 0:
        return None
    c = int(events[0])
    v_r = _velocity(pos, trace.t, c, window)
    out: dict = {"kind": "pedestrian" if hit_ped[c] else "wall", "time": float(trace.t[c])}
    if hit_ped[c]:
        p = int(np.argmin(d_ped[c]))
        rel = trace.peds[c, p] - pos[c]
        v_p = _velocity(trace.peds[:, p], trace.t, c, window, trace.ped_valid[:, p])
        out.update(pedestrian=p, distance=float(d_ped[c, p]))
    else:
        w = int(np.argmin(d_wall[c]))
        x1, y1, x2, y2 = trace.walls[w]
        ab = np.array([x2 - x1, y2 - y1])
        s = float(np.clip(np.dot(pos[c] - [x1, y1], ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0))
        rel = np.array([x1, y1]) + s * ab - pos[c]  # robot centre -> nearest wall point
        v_p = np.zeros(2)
        out.update(wall=w, distance=float(d_wall[c, w]))
    norm = float(np.linalg.norm(rel))
    u = rel / norm if norm > 0 else np.zeros(2)
    robot_approach, ped_approach = float(v_r @ u), float(-(v_p @ u))
    positive = max(robot_approach, 0.0) + max(ped_approach, 0.0)
    out.update(
        robot_speed=float(np.linalg.norm(v_r)),
        ped_speed=float(np.linalg.norm(v_p)) if hit_ped[c] else None,
        robot_approach=robot_approach,
        ped_approach=ped_approach if hit_ped[c] else None,
        closing_speed=robot_approach + ped_approach,
        robot_share=max(robot_approach, 0.0) / positive if positive > 0 else None,
        ped_share=(max(ped_approach, 0.0) / positive if positive > 0 else None) if hit_ped[c] else None,
        standing_robot=bool(np.linalg.norm(v_r) < STANDING_SPEED),
    )
    return out


def pedestrian_counts(trace: Trace) -> dict:
    """{"start": pedestrians at frame 0, "max": most at once, "total": distinct pedestrians of the episode}: they
    differ in worlds with sources and sinks."""
    per_frame = trace.ped_valid.sum(axis=1)  # (T,)
    return {"start": int(per_frame[0]), "max": int(per_frame.max()), "total": int(trace.ped_valid.any(axis=0).sum())}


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
        "plan_ms_p99": plan_ms_p99(trace),
        "contact": contact(trace),
        "pedestrians": pedestrian_counts(trace),
        "tiers": tier_counts(trace),
    }


def tier_counts(trace: Trace) -> dict | None:
    """{tier: planning cycles it decided} over the episode (`Trace.plan_tier`, e.g. "margin", "free",
    "evade-escape"); None when the planner reports no tiers."""
    tiers = [str(t) for t in trace.plan_tier if t]
    return {t: tiers.count(t) for t in sorted(set(tiers))} or None


def collision_causes(episodes: list[dict]) -> dict:
    """Collisions by cause over a run's episode rows (their "contact" entries, `contact`): counts of pedestrian
    and wall contacts; among pedestrian contacts, those into a standing robot, those the pedestrian dominates
    (ped_share >= DOMINANT_SHARE) and those the robot dominates; the median robot speed at contact and the mean
    robot share (None without pedestrian contacts). Rows without a "contact" entry (older runs) are not counted."""
    contacts = [e["contact"] for e in episodes if e.get("contact")]
    ped = [c for c in contacts if c["kind"] == "pedestrian"]
    return {
        "pedestrian": len(ped),
        "wall": sum(c["kind"] == "wall" for c in contacts),
        "standing_robot": sum(bool(c["standing_robot"]) for c in ped),
        "ped_dominated": sum(c["ped_share"] is not None and c["ped_share"] >= DOMINANT_SHARE for c in ped),
        "robot_dominated": sum(c["robot_share"] is not None and c["robot_share"] >= DOMINANT_SHARE for c in ped),
        "robot_speed_median": median_or_none(c["robot_speed"] for c in ped),
        "robot_share_mean": mean_or_none(c["robot_share"] for c in ped),
    }


def summarize(episodes: list[dict]) -> dict:
    """The "summary" of results.json. Rates over all episodes; path_length, time and mean_speed averaged over
    the successful ones (the paper's convention; None when there are none); Wilson 95 % interval on success;
    collisions by cause (`collision_causes`)."""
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
        "collisions": collision_causes(episodes),
    }
