"""Deprecated: use `crowdfm bench`. A thin wrapper kept so that old command lines still work:

    python bench/closed_loop.py --planners goal dwa sfm orca --worlds cumberland_35 lobby_35 freiburg_35 \
        --episodes 30 --out runs/table [--workers 2]

is `crowdfm bench --sweep SWEEP --out runs/table --workers 2` with a one-table sweep of those planners and worlds
(written to OUT/closed_loop_sweep.json), seeds from --seed (1000). The runs go to OUT/cells/PLANNER/WORLD and
the tables to OUT/tables.md (crowdfm.eval.bench); the paper's suite is `crowdfm bench --suite paper`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from crowdfm.eval.bench import PAPER_WORLDS, bench


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", nargs="+", required=True)
    ap.add_argument("--worlds", nargs="+", default=PAPER_WORLDS)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000, help="first episode seed (the benchmark's seeds)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ray", default=None, help="'local' or a Ray cluster address")
    ap.add_argument("--out", default="runs/table")
    args = ap.parse_args()
    print("bench/closed_loop.py is deprecated: use `crowdfm bench` (see crowdfm bench --help)", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sweep = out / "closed_loop_sweep.json"
    reference = "crowdfm" if "crowdfm" in args.planners else args.planners[0]
    sweep.write_text(json.dumps({"episodes": args.episodes, "seed": args.seed, "tables": [{
        "name": "closed_loop", "title": "Closed loop", "planners": args.planners, "worlds": args.worlds,
        "reference": reference}]}, indent=1))
    return bench(out=str(out), sweep=str(sweep), workers=args.workers, ray=args.ray)


if __name__ == "__main__":
    sys.exit(main())
