"""The crowdsurfer planner's cycle, stage by stage, with the autoregressive and the factorised prior.

    python bench/bench_crowdsurfer.py [--world plaza] [--cycles 100] [--threads 1] [--checkpoint DIR]

Each variant drives the robot in the world through the runner's own episode loop (`timing.drive_cycles`), K = 50
samples a cycle, and the planner's own clocks (encode / prior / projection / selection / total) are kept per cycle.
The variants share one VQ-VAE and observation embedding: "autoregressive" draws the 96 codes one by one (96
sequential passes of the prior's layers at one position), "factorised" all at once (one pass). Without
--checkpoint the model is untrained (seeded): its timings are those of a trained one of the same size, not its
behaviour (the robot drives elsewhere, which changes the obstacle counts little). Prints medians (ms) and the
factorised : autoregressive ratio, and writes bench/results/bench_crowdsurfer.json with the machine and its load.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from timing import drive_cycles

from crowdfm import provenance
from crowdfm.models.crowdsurfer.checkpoint import load_crowdsurfer
from crowdfm.models.crowdsurfer.model import CrowdSurferModel, CrowdSurferModelConfig
from crowdfm.models.crowdsurfer.pixelcnn import PriorConfig
from crowdfm.planning.crowdsurfer_planner import CrowdSurferPlanner

STAGES = ("encode", "prior", "projection", "selection", "total")
ROOT = Path(__file__).resolve().parent


class Recorder:
    """Forwards to `inner` and keeps each cycle's `Plan.timings`."""

    def __init__(self, inner):
        self.inner, self.name, self.timings = inner, inner.name, []

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, observation):
        plan = self.inner.plan(observation)
        self.timings.append(plan.timings)
        return plan


def models(checkpoint: str | None) -> dict[str, CrowdSurferModel]:
    """The two variants on one VQ-VAE and embedding (the checkpoint's, or untrained and seeded)."""
    torch.manual_seed(0)
    ar = load_crowdsurfer(checkpoint) if checkpoint else CrowdSurferModel()
    config = ar.config
    fact = CrowdSurferModel(CrowdSurferModelConfig(**{**config.__dict__, "prior": PriorConfig(
        **{**config.prior.to_dict(), "autoregressive": not config.prior.autoregressive})}))
    fact.load_state_dict(ar.state_dict())  # the same weights: only the sampling differs
    pair = {("autoregressive" if m.config.prior.autoregressive else "factorised"): m.eval() for m in (ar, fact)}
    return {k: pair[k] for k in ("autoregressive", "factorised")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="plaza")
    parser.add_argument("--cycles", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--out", default=str(ROOT / "results" / "bench_crowdsurfer.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = provenance.machine()
    rows = {}
    for name, model in models(args.checkpoint).items():
        recorder = Recorder(CrowdSurferPlanner(model=model))
        plan_ms, outcomes = drive_cycles(recorder, args.world, args.cycles + args.warmup, args.seed)
        kept = recorder.timings[args.warmup:]
        rows[name] = {**{s: float(np.median([t[s] for t in kept])) for s in STAGES},
                      "p90_total": float(np.percentile([t["total"] for t in kept], 90)),
                      "runner_plan_ms_median": float(np.median(plan_ms)), "cycles": len(kept), "outcomes": outcomes}
    print(f"crowdsurfer cycle in {args.world}, K = 50, {args.threads} thread(s), medians over {args.cycles} cycles (ms)")
    print(f"{'prior':<16}" + "".join(f"{s:>12}" for s in STAGES) + f"{'p90 total':>12}{'runner':>10}")
    for name, r in rows.items():
        print(f"{name:<16}" + "".join(f"{r[s]:>12.1f}" for s in STAGES) + f"{r['p90_total']:>12.1f}"
              f"{r['runner_plan_ms_median']:>10.1f}")
    ratio = rows["factorised"]["total"] / rows["autoregressive"]["total"]
    print(f"factorised : autoregressive total = {ratio:.3f}")
    result = {"world": args.world, "cycles": args.cycles, "threads": args.threads, "checkpoint": args.checkpoint,
              "rows": rows, "ratio_factorised_to_autoregressive": ratio,
              "machine": {**machine, "load_average_end": provenance.load_average()}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
