"""Collect every `crowdfm run` under a folder (OUT/PLANNER/WORLD/results.json) into one markdown table.

    python bench/collect_tables.py runs/table
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def fmt(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def main(root: str) -> None:
    rows = []
    for path in sorted(Path(root).glob("*/*/results.json")):
        res = json.loads(path.read_text())
        s = res["summary"]
        ms = sorted(e["plan_ms_median"] for e in res["episodes"] if e["plan_ms_median"] is not None)
        rows.append((res["scenario"], res["planner"], s, ms[len(ms) // 2] if ms else None))
    print("| world | planner | episodes | success | 95% CI | collision | timeout | length m | time s | speed m/s | plan ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for world, planner, s, ms in sorted(rows, key=lambda r: (r[0], r[1])):
        lo, hi = s["success_ci95"]
        print(f"| {world} | {planner} | {s['episodes']} | {fmt(s['success_rate'])} | [{lo:.2f}, {hi:.2f}] | "
              f"{fmt(s['collision_rate'])} | {fmt(s['timeout_rate'])} | {fmt(s['path_length'], '.1f')} | "
              f"{fmt(s['time'], '.1f')} | {fmt(s['mean_speed'])} | {fmt(ms, '.1f')} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/table")
