"""Planning time of `crowdfm` with and without a busy neighbour process (issue 12, item 9).

    python bench/bench_busy.py [--world plaza] [--cycles 150] [--budget 15] [--threads 1 0]

The planner drives the robot in the world through the runner's loop (observation -> plan -> controller ->
world.step; a finished episode starts the next seed), and the wall time of each `plan()` call is what the runner
records as `plan_ms`. Each torch thread count (`--threads`; 0 = torch's default for this machine, what a process
gets without crowdfm's thread policy) is measured twice: on its own, and beside a neighbour that keeps one core
busy (a spinning Python subprocess, started before and killed after). A setting stops after `--cycles` cycles or
`--budget` seconds, whichever comes first (but at least 5 cycles); the first `--warmup` cycles are left out.

Prints median and p99 (ms) per setting and the busy/idle ratio, and writes bench/results/bench_busy.json with the
machine (`platform`, `os.cpu_count()`, torch's default thread count, load average at start and end).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from crowdfm import provenance
from crowdfm.planning.base import make_planner
from crowdfm.planning.controller import Controller
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.world import World, WorldConfig
from crowdfm.threads import torch_threads

ROOT = Path(__file__).resolve().parent


def plan_times(planner, world: World, cycles: int, budget: float, warmup: int, seed: int,
               min_cycles: int = 5) -> np.ndarray:
    """Wall time (ms) of each plan() call, driving the robot, after `warmup` cycles: `cycles` of them, or fewer
    once `budget` seconds have passed (but at least `min_cycles`)."""
    robot = world.config.robot
    controller = Controller(robot=robot)  # the limits of the world's RobotSpec
    times, start, episode = [], time.perf_counter(), 0

    def more() -> bool:
        measured = len(times) - warmup
        if measured < min_cycles:
            return True
        return measured < cycles and time.perf_counter() - start < budget

    while more():
        obs, outcome = world.reset(seed + episode), None
        planner.reset()
        while outcome is None and more():
            t0 = time.perf_counter()
            plan = planner.plan(obs)
            times.append((time.perf_counter() - t0) * 1e3)
            if len(times) == warmup:
                start = time.perf_counter()
            obs, outcome = world.step(*controller.command(plan))
        episode += 1
    return np.asarray(times[warmup:])


def spinner() -> subprocess.Popen:
    """A neighbour that keeps one core busy until killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="plaza", help="world name (plaza: the package's own)")
    parser.add_argument("--planner", default="crowdfm")
    parser.add_argument("--cycles", type=int, default=150, help="planning cycles per setting at most")
    parser.add_argument("--budget", type=float, default=15.0, help="seconds per setting at most")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 0],
                        help="torch thread counts (0: torch's default, i.e. no thread policy)")
    parser.add_argument("--warmup", type=int, default=3, help="first cycles left out (not counted in --budget)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--json", default=None, help="where to write the JSON (default bench/results/bench_busy.json)")
    args = parser.parse_args()
    default_threads = torch.get_num_threads()
    machine = provenance.machine()  # torch_threads: the default
    print(f"machine: {machine['platform']} | {machine['processor']} | {machine['cpu_count']} CPUs | torch "
          f"{machine['torch']} (default {default_threads} threads) | load {machine['load_average'][0]:.1f} at start")
    print(f"{args.planner} in {args.world}: wall time of plan() (ms), up to {args.cycles} cycles or {args.budget:.0f} s "
          "per setting; busy: a spinning neighbour process on one core")
    planner = make_planner(args.planner)
    world = World(load_scenario(args.world), WorldConfig())
    header = f"{'threads':>8} {'neighbour':>10} {'cycles':>7} {'median':>8} {'p99':>8} {'busy/idle':>10}"
    print(header)
    print("-" * len(header), flush=True)
    rows, out = [], Path(args.json) if args.json else ROOT / "results" / "bench_busy.json"
    for threads in args.threads:
        n = threads or default_threads
        idle = None
        for neighbour in ("none", "busy"):
            proc = spinner() if neighbour == "busy" else None
            try:
                if proc is not None:
                    time.sleep(0.5)  # let it start spinning
                with torch_threads(n):
                    ms = plan_times(planner, world, args.cycles, args.budget, args.warmup, args.seed)
            finally:
                if proc is not None:
                    proc.kill()
                    proc.wait()
            row = {"threads": n, "policy": "torch_threads" if threads else "torch default", "neighbour": neighbour,
                   "cycles": int(len(ms)), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}
            idle = idle or row
            row["median_busy_over_idle"] = row["median_ms"] / idle["median_ms"]
            rows.append(row)
            print(f"{n:>8} {neighbour:>10} {row['cycles']:>7} {row['median_ms']:>8.1f} {row['p99_ms']:>8.1f} "
                  f"{row['median_busy_over_idle']:>10.2f}", flush=True)
            machine["load_average_end"] = provenance.load_average()
            out.parent.mkdir(parents=True, exist_ok=True)  # rewritten after every row: a killed run keeps its rows
            out.write_text(json.dumps({"machine": machine, "world": args.world, "planner": args.planner,
                                       "cycles": args.cycles, "budget_s": args.budget, "warmup": args.warmup,
                                       "rows": rows}, indent=1) + "\n")
    print(f"load {machine['load_average_end'][0]:.1f} at the end; wrote {out}")


if __name__ == "__main__":
    main()
