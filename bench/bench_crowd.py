"""Time of one 0.1 s crowd step (4 substeps of 0.025 s) against the number of pedestrians.

    python bench/bench_crowd.py            # prints a table, writes bench/results/bench_crowd.json

The world is a 60 m x 60 m hall with eight clusters criss-crossing between corner and edge waypoints (dense
enough that every agent has many neighbours within PEDSIM's 10 m range), and the robot in the middle.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from crowdfm import provenance
from crowdfm.sim.crowd import Crowd
from crowdfm.sim.scenario import AgentCluster, Scenario, Waypoint

COUNTS = (35, 45, 100, 500, 1000)
REPEATS = 30
SIZE = 60.0


def hall(agents: int) -> Scenario:
    s = SIZE
    walls = np.array([[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]], dtype=np.float64)
    spots = {"sw": (5, 5), "se": (s - 5, 5), "ne": (s - 5, s - 5), "nw": (5, s - 5),
             "s": (s / 2, 5), "e": (s - 5, s / 2), "n": (s / 2, s - 5), "w": (5, s / 2)}
    waypoints = {k: Waypoint(k, float(x), float(y), 2.0) for k, (x, y) in spots.items()}
    opposite = {"sw": "ne", "se": "nw", "ne": "sw", "nw": "se", "s": "n", "e": "w", "n": "s", "w": "e"}
    counts = np.full(8, agents // 8) + (np.arange(8) < agents % 8)
    clusters = [
        AgentCluster(float(x + (s / 2 - x) * 0.4), float(y + (s / 2 - y) * 0.4), int(n), 12.0, 12.0, 0,
                     [("waypoint", opposite[k]), ("waypoint", k)])
        for (k, (x, y)), n in zip(spots.items(), counts)
    ]
    return Scenario("bench_hall", walls, waypoints, {}, clusters, np.array([s / 2, s / 2]),
                    np.array([s - 2, s / 2]), (0.0, 0.0, s, s), "bench_crowd.hall")


def time_step(agents: int) -> dict:
    crowd = Crowd(hall(agents), np.random.default_rng(0))
    robot, robot_v = np.array([SIZE / 2, SIZE / 2]), np.array([0.5, 0.0])
    for _ in range(8):  # warm up: agents start moving
        crowd.step(0.025, robot, robot_v)
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(4):
            crowd.step(0.025, robot, robot_v)
        times.append(time.perf_counter() - t0)
    return {"agents": agents, "valid": int(crowd.valid.sum()), "median_ms": 1e3 * float(np.median(times)),
            "p90_ms": 1e3 * float(np.percentile(times, 90))}


def main() -> None:
    machine = provenance.machine()
    rows = [time_step(n) for n in COUNTS]
    base = rows[0]["median_ms"]
    print(f"machine: {machine['platform']}, {machine['cpu_count']} CPUs, OMP_NUM_THREADS={machine['omp_num_threads']}")
    print(f"one 0.1 s control step = 4 substeps of 0.025 s, median of {REPEATS}")
    print(f"{'agents':>7} {'valid':>6} {'median ms':>10} {'p90 ms':>8} {'vs 35':>7} {'real-time x':>12}")
    for r in rows:
        r["ratio_vs_35"] = r["median_ms"] / base
        r["realtime_factor"] = 100.0 / r["median_ms"]
        print(f"{r['agents']:>7} {r['valid']:>6} {r['median_ms']:>10.2f} {r['p90_ms']:>8.2f} "
              f"{r['ratio_vs_35']:>7.1f} {r['realtime_factor']:>12.1f}")
    out = Path(__file__).resolve().parent / "results" / "bench_crowd.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "repeats": REPEATS, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
