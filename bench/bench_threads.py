"""How one `crowdfm` cycle uses the cores it is given: 1 or 2 torch threads, and the K candidates split over two
Python threads (`CrowdFMConfig.split`), interleaved on the same observations.

    python bench/bench_threads.py [--world plaza] [--observations 40] [--repeats 3] [--planner crowdfm]

Observations come from a short closed-loop rollout of the planner in the world. Each setting plans every
observation `--repeats` times, the settings taking turns cycle by cycle (so a change of load hits them alike);
per setting: the median and p90 of the wall time of plan() and of each stage (the planner's clocks) and the
process CPU time per cycle. Prints the table with ratios to the first setting and writes
bench/results/bench_threads.json with the machine and load (on a machine whose cores are busy with other jobs the
extra thread finds no free core: read the load columns).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from crowdfm import provenance
from crowdfm.planning.base import make_planner

ROOT = Path(__file__).resolve().parent
SETTINGS = {"1 thread": (1, 1), "2 torch threads": (2, 1), "split 2 (1 thread each)": (1, 2)}
"""name -> (torch intra-op threads, CrowdFMConfig.split)"""
STAGES = ("encode", "flow", "projection", "selection")


def observations(planner_name: str, world_name: str, count: int, seed: int = 0) -> list:
    from crowdfm.planning.controller import Controller
    from crowdfm.sim.scenario import load_scenario
    from crowdfm.sim.world import World, WorldConfig

    world, planner, out, episode = World(load_scenario(world_name), WorldConfig()), make_planner(planner_name), [], 0
    while len(out) < count:
        obs, outcome = world.reset(seed + episode), None
        planner.reset()
        controller = Controller(robot=world.config.robot)
        while outcome is None and len(out) < count:
            out.append(obs)
            obs, outcome = world.step(*controller.command(planner.plan(obs)))
        episode += 1
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="plaza")
    parser.add_argument("--planner", default="crowdfm")
    parser.add_argument("--observations", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    obs_list = observations(args.planner, args.world, args.observations)
    planners = {name: make_planner(args.planner, split=split) for name, (_, split) in SETTINGS.items()}
    machine = provenance.machine()
    for name, (threads, _) in SETTINGS.items():  # warm-up: traces, numba, allocator
        torch.set_num_threads(threads)
        planners[name].plan(obs_list[0])
    wall = {name: [] for name in SETTINGS}
    cpu = {name: [] for name in SETTINGS}
    stages = {name: [] for name in SETTINGS}
    for _ in range(args.repeats):
        for obs in obs_list:
            for name, (threads, _) in SETTINGS.items():
                torch.set_num_threads(threads)
                c0, t0 = time.process_time(), time.perf_counter()
                plan = planners[name].plan(obs)
                wall[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3)
                stages[name].append(plan.timings)
    torch.set_num_threads(1)
    machine["load_average_end"] = provenance.load_average()
    rows = []
    for name, (threads, split) in SETTINGS.items():
        row = {"setting": name, "torch_threads": threads, "split": split, "cycles": len(wall[name]),
               "median_ms": float(np.median(wall[name])), "p90_ms": float(np.percentile(wall[name], 90)),
               "cpu_ms": float(np.median(cpu[name]))}
        row.update({f"{s}_ms": float(np.median([t[s] for t in stages[name]])) for s in STAGES})
        row["median_over_first"] = row["median_ms"] / (rows[0] if rows else row)["median_ms"]
        rows.append(row)
    print(f"machine: {machine['platform']} | {machine['cpu_count']} CPUs ({machine['cpu_affinity']} usable) | load "
          f"{machine['load_average'][0]:.1f} at start, {machine['load_average_end'][0]:.1f} at the end")
    print(f"{args.planner} in {args.world}, K = 64, {len(obs_list)} observations x {args.repeats}, settings interleaved")
    header = (f"{'setting':<26} {'median':>7} {'p90':>7} {'cpu':>7} {'encode':>7} {'flow':>7} {'proj':>7} "
              f"{'select':>7} {'/first':>7}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['setting']:<26} {r['median_ms']:>7.1f} {r['p90_ms']:>7.1f} {r['cpu_ms']:>7.1f} {r['encode_ms']:>7.1f} "
              f"{r['flow_ms']:>7.1f} {r['projection_ms']:>7.1f} {r['selection_ms']:>7.1f} {r['median_over_first']:>7.2f}")
    out = ROOT / "results" / "bench_threads.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "world": args.world, "planner": args.planner, "rows": rows},
                              indent=1) + "\n")
    print(f"ms; cpu: process CPU time per plan() (all threads); wrote {out}")


if __name__ == "__main__":
    main()
