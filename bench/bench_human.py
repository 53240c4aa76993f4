"""Human episodes (ETH/UCY) and the scorer: how long loading the data and scoring a candidate set take.

    python bench/bench_human.py [--repeats 3] [--scan-stride 5]

1. Per shared human file: median seconds to build every sample without the LiDAR scan, and the per-sample
   cost with the scan (measured on every `scan_stride`-th frame), with the scan's ratio to no scan.
2. The scorer at its default size: median ms for one planning cycle (B = 1, K = 16 / 64 candidates),
   context encoding included, eager, torch threads as set by the environment.
Prints tables of medians and writes bench/results/bench_human.json.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import torch
import tyro

from crowdfm import provenance
from crowdfm.data.human import HumanConfig, human_samples
from crowdfm.models.inputs import observation_batch
from crowdfm.models.scorer import Scorer, ScorerConfig
from crowdfm.observation import Observation
from crowdfm.paths import shared_subdir


def _seconds(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def bench_files(repeats: int, scan_stride: int) -> list[dict]:
    human = shared_subdir("human")
    if human is None:
        print("shared human data not present: skipping the loading benchmark")
        return []
    rows = []
    for path in sorted(human.glob("*.txt")):
        n = sum(1 for _ in human_samples(path, config=HumanConfig(scan=False)))
        plain = statistics.median(_seconds(lambda: list(human_samples(path, config=HumanConfig(scan=False))), repeats))
        m = sum(1 for _ in human_samples(path, stride=scan_stride, config=HumanConfig(scan=False)))
        scanned = statistics.median(_seconds(lambda: list(human_samples(path, stride=scan_stride)), repeats))
        unscanned = statistics.median(_seconds(lambda: list(human_samples(path, stride=scan_stride, config=HumanConfig(scan=False))), repeats))
        rows.append({"file": path.stem, "samples": n, "no_scan_s": plain, "no_scan_ms_per_sample": 1e3 * unscanned / m,
                     "scan_ms_per_sample": 1e3 * scanned / m, "scan_ratio": scanned / unscanned,
                     "scan_all_estimate_s": plain + (scanned - unscanned) / m * n})
    print(f"{'file':<16} {'samples':>8} {'no scan s':>10} {'ms/sample':>10} {'scan ms/sample':>15} {'ratio':>6} {'scan all s (est)':>17}")
    for r in rows:
        print(f"{r['file']:<16} {r['samples']:>8} {r['no_scan_s']:>10.2f} {r['no_scan_ms_per_sample']:>10.3f} "
              f"{r['scan_ms_per_sample']:>15.3f} {r['scan_ratio']:>6.1f} {r['scan_all_estimate_s']:>17.1f}")
    return rows


def bench_scorer(repeats: int) -> list[dict]:
    torch.manual_seed(0)
    scorer = Scorer(ScorerConfig()).eval()
    inputs = observation_batch([Observation.empty()])
    rows = []
    for k in (16, 64):
        candidates = torch.randn(1, k, 2, 11)
        with torch.inference_mode():
            scorer(inputs, candidates)  # warm-up
            times = _seconds(lambda: scorer(inputs, candidates), max(20, 10 * repeats))
        rows.append({"K": k, "median_ms": 1e3 * statistics.median(times)})
    print(f"scorer ({sum(p.numel() for p in scorer.parameters())} parameters, {torch.get_num_threads()} threads)")
    print(f"{'K':>4} {'median ms':>10} {'ratio':>6}")
    for r in rows:
        print(f"{r['K']:>4} {r['median_ms']:>10.2f} {r['median_ms'] / rows[0]['median_ms']:>6.2f}")
    return rows


def main(repeats: int = 3, scan_stride: int = 5) -> None:
    """repeats: runs per measurement (median reported); scan_stride: frame stride of the scanned subset."""
    machine = provenance.machine()
    print(f"machine: {machine}")
    result = {"machine": machine, "repeats": repeats, "scan_stride": scan_stride,
              "files": bench_files(repeats, scan_stride), "scorer": bench_scorer(repeats)}
    out = Path(__file__).parent / "results" / "bench_human.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
