"""The paper's closed-loop table: every planner in every world, same seeds, then one summary table.

    python bench/closed_loop.py --planners goal dwa sfm orca --worlds cumberland_35 lobby_35 freiburg_35 \
        --episodes 30 --out runs/table [--workers 2]

Each (planner, world) is an ordinary `crowdfm run` into OUT/PLANNER/WORLD (resumable: re-running skips finished
episodes). Prints a markdown table and writes OUT/table.json.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from crowdfm.eval.runner import run


def fmt(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--planners", nargs="+", required=True)
    ap.add_argument("--worlds", nargs="+", default=["cumberland_35", "lobby_35", "freiburg_35"])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1000, help="first episode seed (the benchmark's seeds)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/table")
    args = ap.parse_args()
    rows = []
    for world in args.worlds:
        for planner in args.planners:
            out = Path(args.out) / planner / world
            run(planner=planner, scenario=world, out=str(out), episodes=args.episodes, seed=args.seed,
                workers=args.workers)
            res = json.loads((out / "results.json").read_text())
            s = res["summary"]
            plan_ms = sorted(e["plan_ms_median"] for e in res["episodes"] if e["plan_ms_median"] is not None)
            rows.append({"world": world, "planner": planner, **s,
                         "plan_ms_median": plan_ms[len(plan_ms) // 2] if plan_ms else None})
    lines = ["| world | planner | episodes | success | 95% CI | collision | timeout | length m | time s | speed m/s | plan ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["success_ci95"]
        lines.append(f"| {r['world']} | {r['planner']} | {r['episodes']} | {fmt(r['success_rate'])} | "
                     f"[{lo:.2f}, {hi:.2f}] | {fmt(r['collision_rate'])} | {fmt(r['timeout_rate'])} | "
                     f"{fmt(r['path_length'], '.1f')} | {fmt(r['time'], '.1f')} | {fmt(r['mean_speed'])} | "
                     f"{fmt(r['plan_ms_median'], '.1f')} |")
    table = "\n".join(lines)
    print(table)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "table.json").write_text(json.dumps({"machine": platform.platform(), "rows": rows}, indent=2))
    (Path(args.out) / "table.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
