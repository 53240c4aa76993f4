"""Per-stage cycle times of this tree against another source tree (e.g. main before a change), in one run.

    python bench/bench_compare.py --baseline-src ../main/src [--world plaza] [--cycles 60] [--rounds 3]
                                  [--planners crowdfm crowdfm-scorer cfm-noguide cem cem:priest]

Two source trees cannot be imported into one process (both are `crowdfm`), so each round runs one worker process
per tree, alternately (baseline, this tree, baseline, ...), each driving every planner through the runner's own
episode loop (`timing.drive_cycles`) for `--cycles` cycles at 1 torch thread; a change of the machine's load
then hits both trees alike. Per tree and planner the stage medians (the planner's own clocks) and the median and
p99 of the wall time of plan() are pooled over the rounds (the first 3 cycles of each worker left out). Prints
the table with this tree over the baseline (ratios) and writes bench/results/bench_compare.json with the machine
and load. `cem:priest` is `cem` with PRIEST's sizes (`CEMConfig.preset("priest")`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
STAGES = ("encode", "flow", "projection", "selection", "total")
WARMUP = 3


def worker(planners: list[str], world: str, cycles: int, seed: int, clock: str) -> None:
    """Run in a child process with the tree under test first on sys.path: print one JSON line of raw times."""
    import types

    import torch
    from timing import drive_cycles

    from crowdfm.planning import cem, crowdfm_planner
    from crowdfm.planning.base import make_planner

    torch.set_num_threads(1)
    if clock == "cpu":  # the planners' stage clocks read this thread's CPU time instead of the wall clock
        for module in (cem, crowdfm_planner):
            module.time = types.SimpleNamespace(**{**vars(time), "perf_counter": time.thread_time})
    result = {}
    for spec in planners:
        name, _, preset = spec.partition(":")
        planner = make_planner(name, config=preset) if preset else make_planner(name)
        timings = []
        inner = planner.plan

        def plan(obs, inner=inner, timings=timings):
            out = inner(obs)
            timings.append(dict(out.timings))
            return out

        planner.plan = plan
        c0 = time.process_time()
        plan_ms, _ = drive_cycles(planner, world, cycles, seed)
        result[spec] = {"plan_ms": plan_ms[WARMUP:], "timings": timings[WARMUP:cycles],
                        "cpu_s": time.process_time() - c0}
    print(json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-src", required=True, help="the other tree's src folder (e.g. ../main/src)")
    parser.add_argument("--world", default="plaza")
    parser.add_argument("--cycles", type=int, default=60, help="cycles per planner, worker and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--planners", nargs="+", default=["crowdfm", "crowdfm-scorer", "cfm-noguide", "cem", "cem:priest"])
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="what the stage columns measure: wall time, or the planning thread's CPU time (on a "
                             "loaded machine the wall clock also counts the waits for a core; plan() stays wall)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.planners, args.world, args.cycles, args.seed, args.clock)
        return
    trees = {"baseline": str(Path(args.baseline_src).resolve()), "this": str(ROOT.parent / "src")}
    from crowdfm import provenance  # here, not at the top: the worker may run a baseline tree without it

    machine = provenance.machine()
    raw = {tree: {p: {"plan_ms": [], "timings": []} for p in args.planners} for tree in trees}
    t0 = time.perf_counter()
    for r in range(args.rounds):
        for tree, src in trees.items():
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([src, str(ROOT)]), OMP_NUM_THREADS="1")
            out = subprocess.run([sys.executable, __file__, "--worker", "--baseline-src", args.baseline_src,
                                  "--world", args.world, "--cycles", str(args.cycles), "--seed", str(args.seed), "--clock", args.clock,
                                  "--planners", *args.planners], env=env, capture_output=True, text=True, check=True)
            for p, v in json.loads(out.stdout.strip().splitlines()[-1]).items():
                raw[tree][p]["plan_ms"] += v["plan_ms"]
                raw[tree][p]["timings"] += v["timings"]
            print(f"round {r + 1}/{args.rounds} {tree} done ({time.perf_counter() - t0:.0f} s, load "
                  f"{os.getloadavg()[0]:.1f})", flush=True)
    machine["load_average_end"] = provenance.load_average()
    rows = []
    for p in args.planners:
        for tree in trees:
            d = raw[tree][p]
            row = {"planner": p, "tree": tree, "cycles": len(d["plan_ms"]),
                   "plan_ms_median": float(np.median(d["plan_ms"])), "plan_ms_p99": float(np.percentile(d["plan_ms"], 99))}
            for s in STAGES:
                values = [t[s] for t in d["timings"] if s in t]
                row[f"{s}_ms"] = float(np.median(values)) if values else None
            rows.append(row)
    base = {r["planner"]: r for r in rows if r["tree"] == "baseline"}
    for r in rows:
        b = base[r["planner"]]
        r["ratio"] = {k: (r[k] / b[k] if r[k] is not None and b[k] else None)
                      for k in ["plan_ms_median", "plan_ms_p99", *[f"{s}_ms" for s in STAGES]]}
    this = {r["planner"]: r for r in rows if r["tree"] == "this"}
    speedups = {}
    for fm in ("crowdfm",):
        for cem in ("cem", "cem:priest"):
            if fm in this and cem in this:
                speedups[f"{cem} / {fm} (this tree)"] = this[cem]["plan_ms_median"] / this[fm]["plan_ms_median"]
    print(f"machine: {machine['platform']} | {machine['cpu_count']} CPUs | load {machine['load_average'][0]:.1f} at "
          f"start, {machine['load_average_end'][0]:.1f} at the end; {args.world}, 1 torch thread, medians in ms over "
          f"{args.rounds} alternating rounds; stage clocks: {args.clock}")
    header = (f"{'planner':<12} {'tree':<9} {'encode':>7} {'flow':>7} {'proj':>7} {'select':>7} {'total':>7} "
              f"{'plan()':>7} {'p99':>7}")
    print(header)
    print("-" * len(header))
    def fmt(v):
        return f"{v:>7.2f}" if v is not None else f"{'-':>7}"

    for r in rows:
        cells = [r[f"{s}_ms"] for s in STAGES] + [r["plan_ms_median"], r["plan_ms_p99"]]
        print(f"{r['planner']:<12} {r['tree']:<9} " + " ".join(fmt(v) for v in cells))
        if r["tree"] == "this":
            q = r["ratio"]
            cells = [q[f"{s}_ms"] for s in STAGES] + [q["plan_ms_median"], q["plan_ms_p99"]]
            print(f"{'':<12} {'ratio':<9} " + " ".join(fmt(v) for v in cells))
    for k, v in speedups.items():
        print(f"{k}: {v:.2f}x")
    out = ROOT / "results" / "bench_compare.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "world": args.world, "cycles": args.cycles, "rounds": args.rounds,
                               "baseline_src": args.baseline_src, "clock": args.clock, "rows": rows, "speedups": speedups}, indent=1) + "\n")
    print(f"ratio: this tree over the baseline; wrote {out}")


if __name__ == "__main__":
    main()
