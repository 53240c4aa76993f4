"""One full planning cycle of the Crowd-FM planners on real simulator observations, stage by stage.

    python bench/bench_cycle.py [--world plaza] [--cycles 300] [--threads 2 1] [--checkpoint DIR]
        [--planners crowdfm crowdfm-fast cem cem:priest crowdfm:steps=3]

A planner is NAME, NAME:PRESET (cem:priest, `CEMConfig.preset`) or NAME:KEY=VALUE,... (fields of its config, as
`crowdfm run --planner-config` takes them; the crowdfm family gets `--candidates`, and `--checkpoint` when given,
unless the spec sets them). Each planner (crowdfm, cfm, cfm-noguide, crowdfm-scorer, crowdfm-fast; K = 64 by default) drives the robot itself in the world,
through the runner's own episode loop (`crowdfm.eval.runner.simulate_episode`), for `--cycles` planning cycles
(episodes of seed S, S+1, ... capped at that many cycles of time limit). A thin wrapper around the planner
records each cycle's `Plan.timings` (encode / flow / projection / selection / total, the planner's own clocks)
and its process CPU time, so two numbers can be compared:
    stage medians and the planner's `total`, versus
    `plan_ms_median` as the runner defines it (`eval.metrics.plan_ms_median`: the median of the trace's
    `plan_ms`, the runner's wall time of each `planner.plan()` call), pooled over the episodes.
They agree when the planner's clocks cover its whole `plan()` call. Every planner meets the same episodes.
The first `--warmup` cycles of each planner (model load, allocator warm-up) are left out of the stage medians;
the runner's number keeps them, as the runner does (a median barely moves).

Prints a table of medians (ms) with ratios to `crowdfm` at the first thread count and of 1 thread to 2, the
ratio of each `cem` row's runner median to the first crowdfm-family row's (the latency issue asks >= 2x for
`cem`, >= 5x for `cem:priest`), the issue's targets (median <= 20 ms, p99 <= 30 ms), and
writes bench/results/bench_cycle.json with the machine (`platform`, `os.cpu_count()`, load average).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from timing import drive_cycles

from crowdfm import provenance
from crowdfm.observation import Observation
from crowdfm.eval.runner import build_planner, parse_overrides
from crowdfm.planning.base import Plan, make_planner

PLANNERS = ("crowdfm", "cfm", "cfm-noguide", "crowdfm-scorer", "crowdfm-fast")
"""the crowdfm family: the default planners, and the names that take a flow checkpoint and K"""
STAGES = ("encode", "flow", "projection", "selection", "total")
TARGET_MS = 20.0
TARGET_P99_MS = 30.0
ROOT = Path(__file__).resolve().parent


class Recorder:
    """A planner that forwards to `inner` and keeps each cycle's timings and process CPU time (ms)."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name
        self.timings: list[dict[str, float]] = []
        self.cpu_ms: list[float] = []

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, observation: Observation) -> Plan:
        start = time.process_time()
        plan = self.inner.plan(observation)
        self.cpu_ms.append((time.process_time() - start) * 1e3)
        self.timings.append(plan.timings)
        return plan


def planner_from_spec(spec: str, flow_defaults: dict):
    """NAME, NAME:PRESET or NAME:KEY=VALUE,... -> the planner. The crowdfm family gets `flow_defaults`
    (checkpoint, num_samples) under the spec's own settings."""
    name, _, rest = spec.partition(":")
    if rest and "=" not in rest:
        return make_planner(name, config=rest)
    overrides = parse_overrides(tuple(rest.split(","))) if rest else {}
    if name in PLANNERS:
        overrides = {**flow_defaults, **overrides}
    return build_planner(name, overrides)


def run_planner(spec: str, flow_defaults: dict, world_name: str, cycles: int, seed: int, warmup: int) -> dict:
    """Drive `cycles` planning cycles with the planner of `spec` (see planner_from_spec); the medians of its
    stages and the runner's numbers."""
    recorder = Recorder(planner_from_spec(spec, flow_defaults))
    plan_ms, outcomes = drive_cycles(recorder, world_name, cycles, seed)
    kept = recorder.timings[warmup:cycles]
    row = {f"{s}_ms": float(np.median([t.get(s, 0.0) for t in kept])) for s in STAGES}  # cem: no encode/flow
    row.update(plan_ms_median=float(np.median(plan_ms)), plan_ms_p90=float(np.percentile(plan_ms, 90)),
               plan_ms_p99=float(np.percentile(plan_ms, 99)),
               cpu_ms=float(np.median(recorder.cpu_ms[warmup:cycles])), cycles=len(plan_ms), outcomes=outcomes)
    row["runner_over_total"] = row["plan_ms_median"] / row["total_ms"]
    return row


def first_flow_row(rows: list[dict], threads: int) -> dict | None:
    """The first row of a crowdfm-family planner at `threads` torch threads."""
    return next((r for r in rows if r["threads"] == threads and r["planner"].partition(":")[0] in PLANNERS), None)


def cem_ratios(rows: list[dict]) -> dict[str, float]:
    """Each cem row's runner median over the first crowdfm-family row's at the same thread count."""
    out = {}
    for r in rows:
        if r["planner"].partition(":")[0] != "cem":
            continue
        fm = first_flow_row(rows, r["threads"])
        if fm:
            out[f"{r['planner']} / {fm['planner']} ({r['threads']} thr)"] = r["plan_ms_median"] / fm["plan_ms_median"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="plaza", help="world name (plaza: the package's own; cumberland_35 needs the PEDSIM files)")
    parser.add_argument("--cycles", type=int, default=300, help="planning cycles per planner and thread count")
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch thread counts to measure")
    parser.add_argument("--planners", nargs="+", default=list(PLANNERS))
    parser.add_argument("--checkpoint", default=None,
                        help="flow checkpoint folder for every crowdfm-family name (default: each name's own shipped flow)")
    parser.add_argument("--candidates", type=int, default=64, help="K, flow samples per cycle")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--warmup", type=int, default=5, help="first cycles left out of the stage medians")
    args = parser.parse_args()
    checkpoint = args.checkpoint or "each name's own"
    # Field overrides, not a CrowdFMConfig: a config passed to make_planner is used as it is, which would give
    # every name the same pipeline (the registered names differ only in their defaults).
    flow_defaults = {"num_samples": args.candidates, **({"checkpoint": args.checkpoint} if args.checkpoint else {})}
    machine = provenance.machine()
    print(f"machine: {machine['platform']} | {machine['processor']} | {machine['cpu_count']} CPUs | "
          f"torch {machine['torch']} | load {machine['load_average'][0]:.1f} at start (a loaded machine gives upper bounds)")
    print(f"world {args.world}, K = {args.candidates}, checkpoint {checkpoint}; medians over {args.cycles} cycles (ms); "
          f"target {TARGET_MS:.0f} ms")
    width = max(13, *(len(p) for p in args.planners))
    header = (f"{'planner':<{width}} {'thr':>3} {'encode':>7} {'flow':>7} {'proj':>7} {'select':>7} {'total':>7} "
              f"{'runner':>7} {'p90':>7} {'p99':>7} {'cpu':>7} {'run/tot':>7} {'/first':>7} {'/thr0':>6}")
    print(header)
    print("-" * len(header), flush=True)
    rows = []
    out = ROOT / "results" / "bench_cycle.json"
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name in args.planners:
            r = {"planner": name, "threads": threads,
                 **run_planner(name, flow_defaults, args.world, args.cycles, args.seed, args.warmup)}
            r["total_over_first"] = r["total_ms"] / (rows[0] if rows else r)["total_ms"]
            same = [q for q in rows if q["planner"] == name and q["threads"] == args.threads[0]] or [r]
            r["total_over_first_threads"] = r["total_ms"] / same[0]["total_ms"]
            rows.append(r)
            print(f"{name:<{width}} {threads:>3} {r['encode_ms']:>7.1f} {r['flow_ms']:>7.1f} {r['projection_ms']:>7.1f} "
                  f"{r['selection_ms']:>7.1f} {r['total_ms']:>7.1f} {r['plan_ms_median']:>7.1f} {r['plan_ms_p90']:>7.1f} "
                  f"{r['plan_ms_p99']:>7.1f} "
                  f"{r['cpu_ms']:>7.1f} {r['runner_over_total']:>7.3f} {r['total_over_first']:>7.2f} "
                  f"{r['total_over_first_threads']:>6.2f}", flush=True)
            machine["load_average_end"] = provenance.load_average()
            out.parent.mkdir(parents=True, exist_ok=True)  # rewritten after every row: a killed run keeps its rows
            out.write_text(json.dumps({"machine": machine, "world": args.world, "cycles": args.cycles,
                                       "candidates": args.candidates, "checkpoint": checkpoint, "target_ms": TARGET_MS,
                                       "target_p99_ms": TARGET_P99_MS, "rows": rows,
                                       "cem_over_flow": cem_ratios(rows)}, indent=1) + "\n")
    print("total: the planner's own clock; runner: plan_ms_median as the runner computes it (wall time of plan()); "
          "cpu: process CPU time per plan() (all threads); run/tot: runner over total; /first: total over the first "
          f"row; /thr0: over the same planner at {args.threads[0]} thread(s)")
    for threads in args.threads:
        fm = first_flow_row(rows, threads)
        if fm:
            print(f"{threads} thread(s), {fm['planner']}: runner median {fm['plan_ms_median']:.1f} ms "
                  f"(target <= {TARGET_MS:.0f}), p99 {fm['plan_ms_p99']:.1f} ms (target <= {TARGET_P99_MS:.0f})")
    for key, ratio in cem_ratios(rows).items():
        print(f"{key}: {ratio:.2f}x (runner medians, this run)")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
