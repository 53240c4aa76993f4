"""Time of one plan() call of the classical baselines (goal, DWA, SFM, ORCA) with 100 points and 10 pedestrians.

    python bench/bench_baselines.py [--observations 200] [--seed 0]

The observations are random but crowd-like: 100 LiDAR points on arcs of "walls" 0.8-6 m away and 10 tracked
pedestrians 0.8-5 m away walking at up to 1.5 m/s, the subgoal 3 m away in a random direction, the robot
moving at 0-1 m/s. Every planner sees the same sequence. Prints median / p90 ms per call with the ratio to the
`goal` planner (the floor: no avoidance), plus DWA's window resolution as variants, and writes
bench/results/bench_baselines.json. The load average is recorded: on a shared machine the minimum is the
better estimate of the uncontended cost.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np
import tyro

from crowdfm import provenance
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.baselines.dwa import DWAConfig


def crowd_observation(rng: np.random.Generator) -> Observation:
    """One random observation with 100 points and 10 pedestrians (all real, none masked)."""
    centres = rng.uniform(-np.pi, np.pi, 6)
    angles = (centres[:, None] + rng.uniform(-0.4, 0.4, (6, 17))).ravel()[:100]
    radii = np.repeat(rng.uniform(0.8, 6.0, 6), 17)[:100] + rng.normal(0, 0.05, 100)
    points = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)  # (100, 2)
    ped_r, ped_a = rng.uniform(0.8, 5.0, 10), rng.uniform(-np.pi, np.pi, 10)
    peds = np.concatenate([np.stack([ped_r * np.cos(ped_a), ped_r * np.sin(ped_a)], 1), rng.uniform(-1.5, 1.5, (10, 2))], 1)
    heading = rng.uniform(-np.pi / 2, np.pi / 2)
    obs = Observation.empty(goal=3.0 * np.array([np.cos(heading), np.sin(heading)]), velocity=(rng.uniform(0, 1), 0.0))
    obs.points[:], obs.points_mask[:] = points, True
    obs.peds[:], obs.peds_mask[:] = peds, True
    return obs


def time_planner(planner, observations: list[Observation]) -> dict:
    for obs in observations[:10]:  # warm up
        planner.plan(obs)
    planner.reset()
    times = []
    for obs in observations:
        start = time.perf_counter()
        planner.plan(obs)
        times.append(time.perf_counter() - start)
    return {"median_ms": 1e3 * statistics.median(times), "p90_ms": 1e3 * float(np.percentile(times, 90)),
            "min_ms": 1e3 * min(times)}


def main(observations: int = 200, seed: int = 0) -> None:
    """observations: plan() calls per planner; seed: seed of the random observations."""
    machine = provenance.machine()
    rng = np.random.default_rng(seed)
    batch = [crowd_observation(rng) for _ in range(observations)]
    variants = {
        "goal": lambda: make_planner("goal"),
        "dwa": lambda: make_planner("dwa"),
        "dwa 4x11": lambda: make_planner("dwa", config=DWAConfig(num_v=4, num_omega=11)),
        "dwa 10x21": lambda: make_planner("dwa", config=DWAConfig(num_v=10, num_omega=21)),
        "sfm": lambda: make_planner("sfm"),
        "orca": lambda: make_planner("orca"),
    }
    rows = [{"planner": name, **time_planner(build(), batch)} for name, build in variants.items()]
    base = rows[0]["median_ms"]
    machine["load_average_end"] = provenance.load_average()
    print(f"machine: {machine}")
    print(f"{observations} observations, 100 points, 10 pedestrians")
    print(f"{'planner':<10} {'median ms':>10} {'p90 ms':>8} {'min ms':>7} {'x goal':>7}")
    for row in rows:
        row["ratio_to_goal"] = row["median_ms"] / base
        print(f"{row['planner']:<10} {row['median_ms']:>10.3f} {row['p90_ms']:>8.3f} {row['min_ms']:>7.3f} "
              f"{row['ratio_to_goal']:>7.2f}")
    out = Path(__file__).parent / "results" / "bench_baselines.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "observations": observations, "seed": seed, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
