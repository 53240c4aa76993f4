"""Flow-model latency on this CPU: context encoding, and K draws x S Euler steps with and without guidance.

    python bench/bench_flow.py [--reps 30] [--threads 2] [--draws 64] [--steps 5]

One planning cycle encodes the observation once (batch 1) and integrates K draws that share the context.
The scene is full: 100 LiDAR points and 10 pedestrians. Prints a table of medians (ms) and ratios to the
default size, and writes bench/results/bench_flow.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from crowdfm import provenance
from crowdfm.models.flow import CollisionGuidance, FlowModel, FlowModelConfig, GuidanceConfig, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation
from timing import median_ms

SIZES = {
    "small (32,) x1": UNetConfig(channels=(32,), blocks=1),
    "default (32,64) x1": UNetConfig(),
    "large (64,128) x2": UNetConfig(channels=(64, 128), blocks=2),
}
DEFAULT = "default (32,64) x1"


def full_scene(seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    obs = Observation.empty(goal=(6.0, 1.0), velocity=(0.6, 0.0))
    obs.points[:] = rng.uniform(-5, 5, size=(100, 2))
    obs.points_mask[:] = True
    obs.peds[:] = np.concatenate([rng.uniform(-4, 4, size=(10, 2)), rng.normal(size=(10, 2))], axis=1)
    obs.peds_mask[:] = True
    return obs


def single_thread_cpu_ms(fn, reps: int, threads: int) -> float:
    """CPU time of the calling thread with torch on one thread: insensitive to other load on a shared machine."""
    torch.set_num_threads(1)
    try:
        return median_ms(fn, reps, clock=time.thread_time)
    finally:
        torch.set_num_threads(threads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--draws", type=int, default=64)
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = provenance.machine()  # torch_threads: --threads
    inputs = observation_batch([full_scene()])
    rows = []
    for name, unet in SIZES.items():
        torch.manual_seed(0)
        model = FlowModel(FlowModelConfig(unet=unet)).eval()
        generator = torch.Generator().manual_seed(0)
        with torch.no_grad():
            context = model.encode(inputs)
            encode = median_ms(lambda: model.encode(inputs), args.reps)
        row = {
            "model": name,
            "unet_params": sum(p.numel() for p in model.unet.parameters()),
            "encoder_params": sum(p.numel() for p in model.encoder.parameters()),
            "encode_ms": encode,
        }
        full = CollisionGuidance(GuidanceConfig(scale=100.0), inputs)
        nearest20 = CollisionGuidance(GuidanceConfig(scale=100.0, max_points=20), inputs)

        def run(guidance=None):
            return sample(model, context, args.draws, steps=args.steps, generator=generator, guidance=guidance)

        row["flow_ms"] = median_ms(run, args.reps)
        row["guided_ms"] = median_ms(lambda: run(full), args.reps)
        row["guided_20pts_ms"] = median_ms(lambda: run(nearest20), args.reps)
        row["flow_cpu1_ms"] = single_thread_cpu_ms(run, args.reps, args.threads)
        row["guided_cpu1_ms"] = single_thread_cpu_ms(lambda: run(full), args.reps, args.threads)
        rows.append(row)
    base = next(r for r in rows if r["model"] == DEFAULT)
    for r in rows:
        r["flow_ratio_to_default"] = r["flow_ms"] / base["flow_ms"]
        r["flow_cpu1_ratio_to_default"] = r["flow_cpu1_ms"] / base["flow_cpu1_ms"]
        r["guided_over_plain"] = r["guided_ms"] / r["flow_ms"]

    machine["load_average_end"] = provenance.load_average()
    print(f"machine: {machine['platform']} | {machine['processor']} | {machine['cpu_count']} CPUs | torch {machine['torch']} | "
          f"{args.threads} threads | load {machine['load_average'][0]:.1f} at start")
    print(f"K = {args.draws} draws x S = {args.steps} Euler steps, context encoded once (batch 1); medians of {args.reps} runs, ms")
    print("wall clock at the given threads; cpu1 = one torch thread, thread CPU time (robust to other load)")
    header = (f"{'model':<20} {'unet params':>11} {'enc params':>10} {'encode':>7} {'flow':>7} {'guided':>7} {'guided20':>8} "
              f"{'flow/def':>8} {'guid/flow':>9} {'flow cpu1':>9} {'guid cpu1':>9} {'cpu1/def':>8}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['model']:<20} {r['unet_params']:>11,} {r['encoder_params']:>10,} {r['encode_ms']:>7.2f} {r['flow_ms']:>7.1f} "
              f"{r['guided_ms']:>7.1f} {r['guided_20pts_ms']:>8.1f} {r['flow_ratio_to_default']:>8.2f} {r['guided_over_plain']:>9.2f} "
              f"{r['flow_cpu1_ms']:>9.1f} {r['guided_cpu1_ms']:>9.1f} {r['flow_cpu1_ratio_to_default']:>8.2f}")
    out = Path(__file__).resolve().parent / "results" / "bench_flow.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine, "draws": args.draws, "steps": args.steps, "reps": args.reps, "rows": rows}
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
