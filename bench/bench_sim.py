"""Benchmark: one 0.1 s control step of the world (4 crowd substeps + 1080-beam LiDAR + perception + subgoal).

    python bench/bench_sim.py [--repeats 200]

Prints a table of median step times for 35, 45, 100, 500 and 1000 pedestrians in Cumberland (rescaled with
`agents=N`; the package's own `plaza` world when the PEDSIM files are absent) and writes
bench/results/bench_sim.json. The issue's target: <= 5 ms median at 35 pedestrians, close to linear growth.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from crowdfm import provenance
from crowdfm.errors import ScenarioError
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.world import World, WorldConfig


def bench(world_name: str, agents: int, repeats: int) -> dict:
    scenario = load_scenario(world_name, agents=agents)
    world = World(scenario, WorldConfig(time_limit=1e6))
    world.reset(seed=0)
    for _ in range(20):  # warm up, let the crowd spread
        world.step(0.0, 0.0)
    times, crowd_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        world.step(0.0, 0.0)
        times.append(time.perf_counter() - t0)
    for _ in range(repeats):
        t0 = time.perf_counter()
        world.crowd.step(world.config.dt, world.robot.position, world.robot.velocity_world)
        crowd_times.append(time.perf_counter() - t0)
    world.frames.clear()
    return {
        "world": world_name,
        "agents": int(world.crowd.positions.shape[0]),
        "step_ms_median": 1e3 * float(np.median(times)),
        "step_ms_p90": 1e3 * float(np.percentile(times, 90)),
        "crowd_substep_ms_median": 1e3 * float(np.median(crowd_times)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    machine = provenance.machine()
    try:
        load_scenario("cumberland_35")
        world_name = "cumberland_35"
    except ScenarioError:
        world_name = "plaza"
    rows = [bench(world_name, n, args.repeats if n <= 100 else max(20, args.repeats // 5)) for n in (35, 45, 100, 500, 1000)]
    base = rows[0]["step_ms_median"] / rows[0]["agents"]
    print(f"machine: {machine['processor']}, {machine['cpu_count']} cores, numpy {machine['numpy']}")
    print(f"{'agents':>7} {'step ms (median)':>17} {'p90':>7} {'crowd substep ms':>17} {'ms/agent vs 35':>15}")
    for r in rows:
        print(f"{r['agents']:>7} {r['step_ms_median']:>17.2f} {r['step_ms_p90']:>7.2f} {r['crowd_substep_ms_median']:>17.3f}"
              f" {r['step_ms_median'] / r['agents'] / base:>15.2f}")
    out = Path(__file__).parent / "results" / "bench_sim.json"
    out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
