"""Constant-velocity prediction error by look-ahead, in the simulator (episode traces of a run or bench folder) and
on ETH/UCY (real people): median and p90 per horizon, and the p90's growth rate in m/s (the slope through the
origin), the numbers the safety model's margins are calibrated from (crowdfm.eval.prediction).

    python bench/prediction_error.py --traces runs/record/cells/crowdfm --human ../shared/data/human \
        [--near 3] [--json bench/results/prediction_error.json]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from crowdfm import provenance
from crowdfm.eval import prediction as P
from crowdfm.eval.trace import Trace

HORIZONS = (0.4, 0.8, 1.2, 2.0, 3.2)  # multiples of the human data's 0.4 s frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", nargs="*", default=[], help="folders searched for traces/episode_*.npz, grouped by "
                    "the world folder that holds them")
    ap.add_argument("--human", default=None, help="folder of ETH/UCY .txt files")
    ap.add_argument("--near", type=float, default=3.0, help="simulator: count pedestrians within this many m of the robot")
    ap.add_argument("--max-episodes", type=int, default=50, help="simulator: at most this many traces per world")
    ap.add_argument("--json", default=None, help="write the numbers here")
    args = ap.parse_args()
    groups: dict[str, dict] = {}
    by_world = defaultdict(list)
    for folder in args.traces:
        for path in sorted(Path(folder).rglob("traces/episode_*.npz")):
            by_world[f"sim {path.parent.parent.name}"].append(path)
    for name, paths in sorted(by_world.items()):
        parts = defaultdict(list)
        for path in tqdm(paths[: args.max_episodes], desc=name, unit="ep"):
            for h, e in P.trace_errors(Trace.load(path), HORIZONS, near=args.near).items():
                parts[h].append(e)
        groups[name] = {h: np.concatenate(v) for h, v in parts.items()}
    if args.human:
        files = sorted(Path(args.human).glob("*.txt"))
        for path in files:
            groups[f"human {path.stem}"] = P.human_errors(path, HORIZONS)
        groups["human all"] = {h: np.concatenate([groups[f"human {p.stem}"][h] for p in files]) for h in HORIZONS}
    table = {name: P.summary(errors) for name, errors in groups.items()}
    print("| data | " + " | ".join(f"{h:g} s median / p90 m" for h in HORIZONS) + " | p90 growth m/s | median growth m/s | n at 1.2 s |")
    print("|---|" + "---|" * (len(HORIZONS) + 3))
    out = {}
    for name, rows in table.items():
        cells = [f"{r['median']:.2f} / {r['p90']:.2f}" if r["n"] else "-" for r in rows]
        g90, g50 = P.growth_rate(rows, "p90"), P.growth_rate(rows, "median")
        n1 = next(r["n"] for r in rows if r["horizon"] == 1.2)
        print(f"| {name} | " + " | ".join(cells) + f" | {g90:.3f} | {g50:.3f} | {n1} |")
        out[name] = {"rows": rows, "p90_growth": g90, "median_growth": g50}
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": provenance.machine(), "near": args.near,
                                               "command": "python bench/prediction_error.py " + " ".join(
                                                   f"--traces {t}" for t in args.traces)
                                               + (f" --human {args.human}" if args.human else ""),
                                               "groups": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
