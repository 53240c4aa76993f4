"""Timing helpers shared by the benchmarks (run as `python bench/X.py`, so `from timing import ...` resolves here)."""

from __future__ import annotations

import time

import numpy as np


def sample_ms(fn, repeats: int, warmup: int = 3, clock=time.perf_counter) -> np.ndarray:
    """Wall (or `clock`) times of `repeats` calls of fn() after `warmup` untimed calls, in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return np.asarray(times) * 1e3


def median_ms(fn, repeats: int, warmup: int = 3, clock=time.perf_counter) -> float:
    return float(np.median(sample_ms(fn, repeats, warmup, clock)))


def drive_cycles(planner, world_name: str, cycles: int, seed: int) -> tuple[list[float], list[str]]:
    """At least `cycles` planning cycles of `planner` through the runner's own episode loop in `world_name`
    (episodes seeded seed, seed + 1, ..., each cut at `cycles` control steps): the cycles' plan times (ms, the
    first `cycles`) and the episodes' outcomes."""
    from dataclasses import replace

    from crowdfm.eval.runner import simulate_episode
    from crowdfm.sim.scenario import load_scenario
    from crowdfm.sim.world import World, WorldConfig

    config = WorldConfig()
    world = World(load_scenario(world_name), replace(config, time_limit=cycles * config.control_dt))
    plan_ms, outcomes, episode = [], [], 0
    while len(plan_ms) < cycles:
        trace = simulate_episode(world, planner, seed + episode)
        plan_ms.extend(trace.plan_ms[: cycles - len(plan_ms)])
        outcomes.append(trace.outcome)
        episode += 1
    return plan_ms, outcomes
