"""How often does the crowd walk into a robot that stands still on its own route?

    trials = standing_trials(load_scenario("freiburg_35"), CrowdConfig(robot_interaction="body"), seeds=range(5))
    touch_rates(trials)          # {5.0: {...}, 10.0: {...}, 30.0: {...}}

A measurement of the crowd model, not of a planner (bench/bench_standing.py, issue 15). For every seed the world
is reset as an episode would be (`World.reset(seed)`: the same crowd, the same global path), the crowd walks
`warmup` seconds without the robot (so both crowd models reach the same state for a seed), and then, for each of
`points` route points (evenly spaced by arc length along the robot's global path, ends excluded), a copy of that
crowd runs for `horizon` seconds with a standing robot (velocity 0) at the point. A trial is touched at the first
simulation step at which a valid pedestrian's centre is closer than `contact` to the robot's centre (the world's
collision rule, `WorldConfig.ped_collision_distance`). The robot is not dropped onto someone: it is placed at
the first simulation step after the warm-up at which no pedestrian is within `clearance` of the point (as a robot
that drove there would arrive in free space), waiting at most `wait` seconds; a point never clear within that is
skipped and counted as skipped.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.sim.crowd import CrowdConfig
from crowdfm.sim.scenario import Scenario
from crowdfm.sim.world import World, WorldConfig

HORIZONS = (5.0, 10.0, 30.0)
"""the default report: touched within these many seconds after placement"""


@dataclass(frozen=True)
class StandingTrial:
    seed: int
    point: int
    """index of the route point, 0 .. points - 1"""
    position: tuple[float, float]
    """the robot's place, world frame, m"""
    skipped: bool
    """the point was never clear (no pedestrian within `clearance`) within `wait` s of the warm-up: not run"""
    placed_at: float
    """seconds after the warm-up at which the robot was placed (nan when skipped)"""
    first_contact: float | None
    """seconds from placement to the first contact; None: no contact within the horizon (or skipped)"""
    min_distance: float
    """closest pedestrian centre distance until the first contact or the horizon, m (inf when skipped)"""

    def as_dict(self) -> dict:
        return {"seed": self.seed, "point": self.point, "position": list(self.position), "skipped": self.skipped,
                "placed_at": None if self.skipped else self.placed_at, "first_contact": self.first_contact,
                "min_distance": self.min_distance if np.isfinite(self.min_distance) else None}


def route_points(path: np.ndarray, count: int) -> np.ndarray:
    """(count, 2) points at arc-length fractions k / (count + 1), k = 1 .. count, of the polyline path (N, 2)."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(path) == 0:
        raise ConfigError("route_points: path must hold at least one point, got none")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)  # (N - 1,)
    s = np.concatenate([[0.0], np.cumsum(seg)])  # (N,) arc length at each vertex
    want = s[-1] * np.arange(1, count + 1) / (count + 1)  # (count,)
    return np.stack([np.interp(want, s, path[:, 0]), np.interp(want, s, path[:, 1])], axis=1)


def standing_trials(
    scenario: Scenario,
    crowd: CrowdConfig = CrowdConfig(),
    seeds=range(3),
    points: int = 9,
    warmup: float = 15.0,
    horizon: float = 30.0,
    clearance: float = 1.0,
    wait: float = 5.0,
    world: WorldConfig | None = None,
) -> list[StandingTrial]:
    """Run every (seed, route point) trial (module docstring); the crowd steps at the world's dt with `crowd`'s
    model. Returns the trials in seed-major order. A trial stops at its first contact."""
    for name, value in (("points", points), ("warmup", warmup), ("horizon", horizon), ("clearance", clearance),
                        ("wait", wait)):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
        if not ok or value < 0 or (name in ("points", "horizon") and value <= 0):
            raise ConfigError(f"standing_trials {name} must be a {'positive' if name in ('points', 'horizon') else 'non-negative'} "
                              f"finite number, got {value!r}")
    if int(points) != points:
        raise ConfigError(f"standing_trials points must be an integer, got {points!r}")
    config = replace(world or WorldConfig(), crowd=crowd)
    dt, contact = config.dt, config.ped_collision_distance
    env = World(scenario, config)
    trials = []
    for seed in seeds:
        env.reset(seed=int(seed))
        warm = env.crowd
        for _ in range(int(round(warmup / dt))):
            warm.step(dt)
        places = route_points(env.global_path, int(points))  # (points, 2)
        found: dict[int, StandingTrial] = {}
        for wait_step in range(int(round(wait / dt)) + 1):
            if wait_step:
                warm.step(dt)
            for k in range(len(places)):
                if k in found or (warm.valid.any() and np.linalg.norm(
                        warm.positions[warm.valid] - places[k], axis=1).min() < clearance):
                    continue
                found[k] = _trial(copy.deepcopy(warm), places[k], int(seed), k, wait_step * dt, dt, horizon, contact)
            if len(found) == len(places):
                break
        for k, place in enumerate(places):
            trials.append(found.get(k) or StandingTrial(int(seed), k, (float(place[0]), float(place[1])), True,
                                                        float("nan"), None, float("inf")))
    return trials


def _trial(crowd, place: np.ndarray, seed: int, point: int, placed_at: float, dt: float, horizon: float,
           contact: float) -> StandingTrial:
    """Run `crowd` (a copy: it is stepped) with a standing robot at place (2,) until the first contact or horizon."""
    still = np.zeros(2)
    first, closest = None, float("inf")
    for step in range(1, int(round(horizon / dt)) + 1):
        crowd.step(dt, robot_position=place, robot_velocity=still)
        if crowd.valid.any():
            closest = min(closest, float(np.linalg.norm(crowd.positions[crowd.valid] - place, axis=1).min()))
        if closest < contact:
            first = step * dt
            break
    return StandingTrial(seed, point, (float(place[0]), float(place[1])), False, placed_at, first, closest)


def touch_rates(trials: list[StandingTrial], horizons=HORIZONS) -> dict[float, dict]:
    """Per horizon h: {"touched": trials with a first contact within h s, "trials": trials run (not skipped),
    "rate": touched / trials (nan for none), "skipped": skipped trials}."""
    run = [t for t in trials if not t.skipped]
    out = {}
    for h in horizons:
        touched = sum(t.first_contact is not None and t.first_contact <= h + 1e-9 for t in run)
        out[float(h)] = {"touched": touched, "trials": len(run), "rate": touched / len(run) if run else float("nan"),
                         "skipped": len(trials) - len(run)}
    return out
