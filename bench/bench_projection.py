"""Projection and `cem` cycle timings on this CPU: python bench/bench_projection.py [--repeats R] [--threads T]

Projection: B candidates (64 / 256 / 1000), 13 iterations, 30 obstacles (20 points + 10 moving pedestrians),
50 time samples, float32, torch.set_num_threads(T) (default 1: what `crowdfm run` workers use; on 2 cores
1 thread is faster than 2 at B = 64, slower at B = 1000). CEM: one planning cycle (warm, after 2 warm-up cycles) in a
crowded scene with PRIEST's sizes (200 samples, 80 elites, 12 iterations) and with the default and fast presets.
Prints medians and ratios; writes bench/results/bench_projection.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from crowdfm import provenance
from crowdfm.observation import Observation
from crowdfm.planning.cem import CEMConfig, CEMPlanner
from crowdfm.planning.projection import Projection, ProjectionConfig
from timing import median_ms, sample_ms


def projection_problem(B: int, rng: np.random.Generator):
    line = np.linspace(0.0, 4.0, 11)
    coeffs = np.stack([line, np.zeros(11)])[None] + rng.normal(0, 0.5, (B, 2, 11))
    points = np.concatenate([rng.uniform([0, -3], [5, 3], (20, 2)), np.zeros((20, 2))], axis=1)
    peds = np.concatenate([rng.uniform([0, -3], [5, 3], (10, 2)), rng.normal(0, 0.8, (10, 2))], axis=1)
    obstacles = np.concatenate([points, peds])[None]
    radii = np.r_[np.full(20, 0.1), np.full(10, 0.35)]
    init = np.array([[[0.0, 0.0], [0.6, 0.0], [0.0, 0.0]]])
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return t(coeffs), t(init), t(obstacles), torch.ones(1, 30, dtype=torch.bool), t(radii)


def crowded_observation(rng: np.random.Generator) -> Observation:
    obs = Observation.empty(goal=(10.0, 0.0), velocity=(0.6, 0.0))
    centres = rng.uniform([1.5, -3], [6, 3], (4, 2))
    pts = (centres[:, None] + rng.normal(0, 0.3, (4, 25, 2))).reshape(-1, 2)
    obs.points[:] = pts[np.argsort(np.linalg.norm(pts, axis=1))]
    obs.points_mask[:] = True
    obs.peds[:] = np.concatenate([rng.uniform([0.5, -4], [7, 4], (10, 2)), rng.normal(0, 0.7, (10, 2))], axis=1)
    obs.peds_mask[:] = True
    return obs


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = provenance.machine()  # torch_threads: --threads
    rng = np.random.default_rng(0)
    rows = []
    proj = Projection(ProjectionConfig())
    for B in (64, 256, 1000):
        problem = projection_problem(B, rng)
        times = sample_ms(lambda: proj.project(*problem), args.repeats if B < 1000 else max(5, args.repeats // 3))
        rows.append({"case": f"projection B={B}", "median_ms": float(np.median(times)),
                     "quartiles_ms": [float(q) for q in np.percentile(times, [25, 75])]})
    obs = crowded_observation(rng)
    for name in ("priest", "default", "fast"):
        planner = CEMPlanner(CEMConfig.preset(name))
        stages = []

        def cycle():
            stages.append(planner.plan(obs).timings)

        ms = median_ms(cycle, max(5, args.repeats // 3), warmup=2)
        stage_ms = {k: float(np.median([s[k] for s in stages])) for k in stages[0]}
        rows.append({"case": f"cem cycle ({name})", "median_ms": ms, "stages_ms": stage_ms})
    base = rows[0]["median_ms"]
    cem_default = next(r["median_ms"] for r in rows if r["case"] == "cem cycle (default)")
    for r in rows:
        r["ratio"] = r["median_ms"] / (base if r["case"].startswith("projection") else cem_default)
    print(f"machine: {machine}")
    print(f"{'case':<28}{'median ms':>12}{'ratio':>9}   ratio: to projection B=64 / to cem default; quartiles in ms")
    for r in rows:
        extra = "  " + ", ".join(f"{k} {v:.1f}" for k, v in r.get("stages_ms", {}).items())
        if "quartiles_ms" in r:
            extra = "  quartiles {:.2f} / {:.2f}".format(*r["quartiles_ms"])
        print(f"{r['case']:<28}{r['median_ms']:>12.2f}{r['ratio']:>9.2f}{extra}")
    out = Path(__file__).resolve().parent / "results" / "bench_projection.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
