"""The expert's own closed-loop success in two datasets made from the same work items (same `--seed`, `--worlds`,
`--executors`; e.g. with and without `--expert-future`), paired by item: per world family, success with Wilson
95% intervals and the exact McNemar test on the items both hold. Reads the manifests only (meta["episodes"]).

    python bench/teacher_paired.py data/teacher_f0 data/teacher_f3 [--json bench/results/teacher_paired.json]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from crowdfm import provenance
from crowdfm.eval.stats import paired_mcnemar, wilson_interval


def episodes(folder: str) -> dict[int, dict]:
    meta = json.loads((Path(folder) / "manifest.json").read_text())["meta"]
    if "episodes" not in meta:
        raise SystemExit(f"{folder}: its manifest has no per-episode records (made before they were kept)")
    return {e["index"]: e for e in meta["episodes"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", help="dataset folder A (e.g. the present-only expert)")
    ap.add_argument("b", help="dataset folder B (e.g. the expert with foresight)")
    ap.add_argument("--json", default=None, help="write the numbers here")
    args = ap.parse_args()
    A, B = episodes(args.a), episodes(args.b)
    common = sorted(set(A) & set(B))
    for i in common:
        if (A[i]["family"], A[i]["seed"]) != (B[i]["family"], B[i]["seed"]):
            raise SystemExit(f"item {i} differs between the two datasets: not made from the same work items")
    groups = defaultdict(list)
    for i in common:
        groups[A[i]["family"]].append(i)
    groups["all"] = common
    rows = []
    print(f"{'family':<16}{'pairs':>6}  {'A success':<22}{'B success':<22}{'only A':>7}{'only B':>7}{'p':>8}")
    for family, items in groups.items():
        a = {i: A[i]["outcome"] == "success" for i in items}
        b = {i: B[i]["outcome"] == "success" for i in items}
        m = paired_mcnemar(a, b)
        sa, sb, n = sum(a.values()), sum(b.values()), len(items)
        ca, cb = wilson_interval(sa, n), wilson_interval(sb, n)
        rows.append({"family": family, "pairs": n, "a_successes": sa, "b_successes": sb, "a_ci95": ca, "b_ci95": cb,
                     "only_a": m["only_a"], "only_b": m["only_b"], "p": m["p"],
                     "b_outcomes_where_a_failed": sorted(B[i]["outcome"] for i in items if not a[i])})
        print(f"{family:<16}{n:>6}  {sa:>2}/{n:<3} [{ca[0]:.2f}, {ca[1]:.2f}]    {sb:>2}/{n:<3} [{cb[0]:.2f}, {cb[1]:.2f}]"
              f"    {m['only_a']:>7}{m['only_b']:>7}{m['p']:>8.4f}")
    if args.json:
        out = {"a": args.a, "b": args.b, "machine": provenance.machine(), "rows": rows}
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
