"""How often each crowd model walks into a robot standing still on its own route (issue 15, sim/standing.py).

    python bench/bench_standing.py                       # freiburg_35 + lobby_35, pedsim + body, seeds 0-1
    python bench/bench_standing.py --seeds 10 --worlds freiburg_35

For every world, crowd model and seed: the episode's crowd (World.reset(seed)) walks 15 s, then a robot stands
at each of 9 points of its global path (arc-length fractions 1/10 .. 9/10) for 30 s, placed once no pedestrian
is within 1 m. A trial is touched when a pedestrian's centre comes within 0.5 m of the robot's (the world's
collision rule). Prints touched / trials within 5, 10 and 30 s (with Wilson 95% intervals) and writes
bench/results/bench_standing.json with the machine, load average and every trial. Both models see the same
crowd at placement for a seed (the warm-up has no robot), so their rows are paired. The default run takes a
few minutes on one core.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from crowdfm import provenance
from crowdfm.sim.crowd import ROBOT_INTERACTIONS, CrowdConfig
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.standing import HORIZONS, standing_trials, touch_rates


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of k successes in n trials ((nan, nan) for n = 0)."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", nargs="+", default=["freiburg_35", "lobby_35"])
    ap.add_argument("--models", nargs="+", default=list(ROBOT_INTERACTIONS), choices=ROBOT_INTERACTIONS)
    ap.add_argument("--seeds", type=int, default=2, help="seeds 0 .. N-1 (default 2)")
    ap.add_argument("--points", type=int, default=9)
    ap.add_argument("--warmup", type=float, default=15.0)
    ap.add_argument("--horizon", type=float, default=30.0)
    ap.add_argument("--json", default=None, help="where to write the JSON (default bench/results/bench_standing.json)")
    args = ap.parse_args(argv)
    machine = provenance.machine()
    horizons = tuple(h for h in HORIZONS if h <= args.horizon) or (args.horizon,)
    rows, everything = [], []
    for world in args.worlds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # spawn shortfalls are counted by the crowd itself
            scenario = load_scenario(world)
        for model in args.models:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                trials = standing_trials(scenario, CrowdConfig(robot_interaction=model), seeds=range(args.seeds),
                                         points=args.points, warmup=args.warmup, horizon=args.horizon)
            rates = touch_rates(trials, horizons)
            run = [t for t in trials if not t.skipped]
            untouched = [t.min_distance for t in run if t.first_contact is None]
            row = {"world": world, "crowd": model, "trials": len(run), "skipped": len(trials) - len(run),
                   "seconds": time.perf_counter() - t0,
                   "median_closest_untouched": float(np.median(untouched)) if untouched else None,
                   "touched": {f"{h:g}": {**r, "wilson95": list(wilson(r["touched"], r["trials"]))}
                               for h, r in rates.items()}}
            rows.append(row)
            everything += [{"world": world, "crowd": model, **t.as_dict()} for t in trials]
            cells = "  ".join(f"{r['touched']:>3}/{r['trials']:<3} {r['rate']:5.1%}" for r in rates.values())
            print(f"{world:<13} {model:<7} {cells}  skipped {row['skipped']:>2}  {row['seconds']:5.0f} s", flush=True)
    machine["load_average_end"] = provenance.load_average()
    print(f"touched within {', '.join(f'{h:g}' for h in horizons)} s of standing; seeds 0-{args.seeds - 1}, "
          f"{args.points} route points, {args.warmup:g} s warm-up; load average {machine['load_average'][0]:.1f}"
          f" -> {machine['load_average_end'][0]:.1f} on {machine['cpu_count']} CPUs")
    out = Path(args.json) if args.json else Path(__file__).resolve().parent / "results" / "bench_standing.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    settings = {"command": "python bench/bench_standing.py " + " ".join(sys.argv[1:] if argv is None else argv),
                "seeds": args.seeds, "points": args.points, "warmup": args.warmup, "horizon": args.horizon,
                "clearance": 1.0, "wait": 5.0, "contact": 0.5, "crowd_body": {
                    k: getattr(CrowdConfig(), k) for k in ("body_radius", "body_weight", "body_sigma", "body_range")}}
    out.write_text(json.dumps({"machine": machine, "settings": settings, "rows": rows, "trials": everything},
                              indent=2, default=lambda x: None if isinstance(x, float) and not math.isfinite(x) else x))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
