"""Rewrite the tables of a `crowdfm bench` folder from the episodes it holds, without running anything:

    python bench/collect_tables.py runs/paper        # == crowdfm bench --out runs/paper --tables-only

(OUT/tables.md, OUT/tables/NAME.{md,tex,json}, OUT/plots/; the sweep is the one recorded in OUT/bench.json.)
"""

from __future__ import annotations

import sys

from crowdfm.eval.bench import bench

if __name__ == "__main__":
    sys.exit(bench(out=sys.argv[1] if len(sys.argv) > 1 else "runs/paper", tables_only=True))
