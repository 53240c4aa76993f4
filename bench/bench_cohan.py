"""Cycle time of planner "cohan" (CoHAN 2.0's human-aware TEB) on real simulator observations, on one core.

    python bench/bench_cohan.py [--worlds plaza lobby_35] [--cycles 200] [--seed 0] [--solver lm] [--compare]

The planner drives the robot itself through the runner's own episode loop (`eval.runner.simulate_episode`),
for `--cycles` planning cycles per world (episodes of seed S, S+1, ... each capped at that many cycles);
`lobby_35` needs the PEDSIM files (`../shared/data/scenarios`) and is skipped without them. Reports the median
and p99 of the runner's wall time per `plan()` call (`Trace.plan_ms`) and of its process CPU time, the share
of cycles over the 100 ms budget (TEB runs at 10 Hz), the median by mode (single / dual / velobs / backoff), and the episodes' outcomes.
`--compare` runs, on every cycle's observation, a second planner with the reference backend (`CoHANConfig(
backend="numpy")`: the edge functions of `teb_edges`, numpy) beside the default one (compiled kernels) and reports
both CPU times per cycle (medians and their ratio, same observations, same run) and the largest difference of
their bands, human bands and commands (the same optimum: differences at rounding level, e.g. < 1e-9 m).
Each planner makes one untimed plan first (`warm_up`: numba loads its compiled kernels on first use).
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
from crowdfm.observation import Observation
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


class Comparer(ModeRecorder):
    """A ModeRecorder of the default planner that also runs the reference backend on each observation (untimed
    in `cpu_ms`, timed in `ref_cpu_ms`) and keeps the largest difference of their plans per cycle."""

    def __init__(self, inner, reference):
        super().__init__(inner)
        self.reference = reference
        self.ref_cpu_ms: list[float] = []
        self.diffs: list[float] = []

    def reset(self) -> None:
        super().reset()
        self.reference.reset()

    def plan(self, observation):
        start = time.process_time()
        ref = self.reference.plan(observation)
        self.ref_cpu_ms.append((time.process_time() - start) * 1e3)
        plan = super().plan(observation)
        self.diffs.append(plan_difference(plan, ref))
        return plan


def plan_difference(a, b) -> float:
    """Largest absolute difference of two cohan plans' bands, time steps, human bands and commands (inf when
    their shapes or modes differ)."""
    if a.info.get("mode") != b.info.get("mode") or (a.command is None) != (b.command is None):
        return float("inf")
    pairs = [(a.command, b.command)] if a.command is not None else []
    pairs += [(a.info.get(k), b.info.get(k)) for k in ("band", "band_dts") if k in a.info or k in b.info]
    ha, hb = a.info.get("human_bands", []), b.info.get("human_bands", [])
    if len(ha) != len(hb):
        return float("inf")
    pairs += list(zip(ha, hb))
    worst = 0.0
    for x, y in pairs:
        x, y = np.asarray(x, float), np.asarray(y, float)
        if x.shape != y.shape:
            return float("inf")
        worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)))
    return worst


def warm_up(planner) -> None:
    """One untimed dual-band plan among points and two near moving humans: loads every compiled kernel (numba's
    disk cache, or its first compilation) outside the timed cycles."""
    obs = Observation.empty(goal=(3.0, 0.0), velocity=(0.5, 0.0))
    obs.points[:3], obs.points_mask[:3] = [[1.5, 1.0], [1.5, -1.0], [2.0, 1.2]], True
    obs.peds[:2], obs.peds_mask[:2] = [[1.5, 0.3, -0.8, 0.0], [1.8, -0.4, -0.6, 0.2]], True
    planner.plan(obs)
    planner.reset()


def run_world(world_name: str, cycles: int, seed: int, solver: str, compare: bool = False) -> dict:
    planner = CoHANPlanner(CoHANConfig(solver=solver))
    warm_up(planner)
    if compare:
        reference = CoHANPlanner(CoHANConfig(solver=solver, backend="numpy"))
        warm_up(reference)
        recorder = Comparer(planner, reference)
    else:
        recorder = ModeRecorder(planner)
    plan_ms, outcomes = drive_cycles(recorder, world_name, cycles, seed)
    ms = np.asarray(plan_ms)
    modes = np.asarray(recorder.modes[: len(ms)])
    cpu = np.asarray(recorder.cpu_ms[: len(ms)])
    row = {}
    if compare:
        ref = np.asarray(recorder.ref_cpu_ms[: len(ms)])
        diffs = np.asarray(recorder.diffs[: len(ms)])
        row = {"reference_cpu_median_ms": float(np.median(ref)), "reference_cpu_p99_ms": float(np.percentile(ref, 99)),
               "speedup_cpu_median": float(np.median(ref) / np.median(cpu)),
               "max_plan_difference": float(diffs.max()), "cycles_differing_1e-9": int((diffs > 1e-9).sum())}
    return {**row, "world": world_name, "cycles": len(ms), "median_ms": float(np.median(ms)),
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
    parser.add_argument("--compare", action="store_true", help="also run the numpy reference backend on every "
                        "observation: CPU ratio and the largest plan difference")
    args = parser.parse_args()
    machine = provenance.machine()
    rows = []
    for name in args.worlds:
        try:
            rows.append(run_world(name, args.cycles, args.seed, args.solver, args.compare))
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
    if args.compare:
        print(f"{'world':<12} {'ref cpu med':>11} {'ref cpu p99':>11} {'cpu med':>8} {'ratio':>6} {'max plan diff':>14}")
        for r in rows:
            print(f"{r['world']:<12} {r['reference_cpu_median_ms']:>11.1f} {r['reference_cpu_p99_ms']:>11.1f} "
                  f"{r['cpu_median_ms']:>8.1f} {r['speedup_cpu_median']:>6.2f} {r['max_plan_difference']:>14.2e}")
    out = ROOT / "results" / ("bench_cohan_compare.json" if args.compare else "bench_cohan.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "args": vars(args), "budget_ms": BUDGET_MS, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
