"""Cycle time of planner "cohan" (CoHAN 2.0's human-aware TEB) on real simulator observations, on one core.

    python bench/bench_cohan.py [--worlds plaza lobby_35] [--cycles 200] [--seed 0] [--solver lm]

The planner drives the robot itself through the runner's own episode loop (`eval.runner.simulate_episode`),
for `--cycles` planning cycles per world (episodes of seed S, S+1, ... each capped at that many cycles);
`lobby_35` needs the PEDSIM files (`../shared/data/scenarios`) and is skipped without them. Reports the median
and p99 of the runner's wall time per `plan()` call (`Trace.plan_ms`) and of its process CPU time, the share
of cycles over the 100 ms budget (TEB runs at 10 Hz), the median by mode (single / dual / velobs / backoff), and the episodes' outcomes.
Single-threaded by construction (numpy/scipy on small sparse matrices; BLAS threads pinned to 1 here).
Writes bench/results/bench_cohan.json with the machine and its load average: on a shared machine the numbers
are upper bounds of the uncontended cost.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from pathlib import Path

import numpy as np
from timing import drive_cycles

from crowdfm import provenance
from crowdfm.errors import ScenarioError
from crowdfm.planning.baselines.cohan import CoHANConfig, CoHANPlanner

ROOT = Path(__file__).resolve().parent
BUDGET_MS = 100.0


class ModeRecorder:
    """Forwards to a planner and keeps each cycle's mode, the planner's own total (ms) and the process CPU time
    of the call (ms: on a machine shared with other work, closer than wall time to what one free core needs)."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name
        self.modes: list[str] = []
        self.totals: list[float] = []
        self.cpu_ms: list[float] = []

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, observation):
        start = time.process_time()
        plan = self.inner.plan(observation)
        self.cpu_ms.append((time.process_time() - start) * 1e3)
        self.modes.append(plan.info.get("mode", "?"))
        self.totals.append(plan.timings.get("total", float("nan")))
        return plan


def run_world(world_name: str, cycles: int, seed: int, solver: str) -> dict:
    recorder = ModeRecorder(CoHANPlanner(CoHANConfig(solver=solver)))
    plan_ms, outcomes = drive_cycles(recorder, world_name, cycles, seed)
    ms = np.asarray(plan_ms)
    modes = np.asarray(recorder.modes[: len(ms)])
    cpu = np.asarray(recorder.cpu_ms[: len(ms)])
    return {"world": world_name, "cycles": len(ms), "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p99_ms": float(np.percentile(cpu, 99)),
            "over_budget": float((ms > BUDGET_MS).mean()),
            "by_mode": {m: {"cycles": int((modes == m).sum()), "median_ms": float(np.median(ms[modes == m]))}
                        for m in sorted(set(modes.tolist()))},
            "outcomes": outcomes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=["plaza", "lobby_35"])
    parser.add_argument("--cycles", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solver", default="lm", choices=["lm", "trf"])
    args = parser.parse_args()
    machine = provenance.machine()
    rows = []
    for name in args.worlds:
        try:
            rows.append(run_world(name, args.cycles, args.seed, args.solver))
        except ScenarioError as exc:  # lobby_35 without the PEDSIM files
            print(f"skipped {name}: {exc}")
    machine["load_average_end"] = provenance.load_average()
    print(f"machine: {machine}")
    print(f"planner cohan, solver {args.solver}, {args.cycles} cycles per world, budget {BUDGET_MS:.0f} ms")
    print(f"{'world':<12} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'> budget':>9} {'cpu med':>8} {'cpu p99':>8}"
          "  by mode (cycles: median ms)")
    for r in rows:
        modes = ", ".join(f"{m} ({v['cycles']}: {v['median_ms']:.0f})" for m, v in r["by_mode"].items())
        print(f"{r['world']:<12} {r['median_ms']:>10.1f} {r['p99_ms']:>8.1f} {r['max_ms']:>8.1f} "
              f"{100 * r['over_budget']:>8.0f}% {r['cpu_median_ms']:>8.1f} {r['cpu_p99_ms']:>8.1f}  {modes}")
    out = ROOT / "results" / "bench_cohan.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "args": vars(args), "budget_ms": BUDGET_MS, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
