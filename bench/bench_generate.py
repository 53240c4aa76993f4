"""Expert-data generation throughput: samples per second of `crowdfm generate-data`, by workers and expert preset.

    python bench/bench_generate.py [--samples 200] [--repeats 3]

Each run generates into a fresh temporary folder (worker start-up included, as a user sees it). Prints a table
of medians with ratios to the first variant and writes bench/results/bench_generate.json.
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

import tyro

from crowdfm import provenance
from crowdfm.data.generate import GenerateConfig, generate


def main(samples: int = 200, repeats: int = 3, workers: tuple[int, ...] = (1, 2), presets: tuple[str, ...] = ("fast",),
         seed: int = 0) -> None:
    """samples: samples per run; repeats: runs per variant; workers: worker counts; presets: cem presets; seed: seed."""
    machine = provenance.machine()
    rows = []
    for preset in presets:
        for w in workers:
            rates = []
            for r in range(repeats):
                config = GenerateConfig(seed=seed + r, expert_preset=preset, episodes_per_shard=max(2, 2 * w))
                with tempfile.TemporaryDirectory() as tmp:
                    run = generate(Path(tmp) / "d", samples, config, workers=w, progress=False)
                rates.append(run["samples_per_second"])
            rows.append({"preset": preset, "workers": w, "median_samples_per_second": statistics.median(rates),
                         "runs": rates})
    base = rows[0]["median_samples_per_second"]
    machine["load_average_end"] = provenance.load_average()
    print(f"machine: {machine}")
    print(f"{'preset':<10} {'workers':>7} {'samples/s (median)':>19} {'ratio':>6}")
    for row in rows:
        print(f"{row['preset']:<10} {row['workers']:>7} {row['median_samples_per_second']:>19.2f} "
              f"{row['median_samples_per_second'] / base:>6.2f}")
    out = Path(__file__).parent / "results" / "bench_generate.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "samples": samples, "repeats": repeats, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
