"""The obstacle work of one `crowdfm` planning cycle: built once and cut, against built four times over.

    python bench/bench_obstacles.py [--world freiburg_35] [--cycles 80] [--rounds 5]

A `crowdfm` cycle needs four obstacle sets of one observation: the guidance's nearest points, the projection's
nearest points and tracks, the cost function's scene (every slot) and `Plan.safe`'s (every slot). The planner now
builds the full set once (`SafetyModel.obstacles`) and cuts the other two from it (`ObstacleSet.nearest`, the same
tensors, tests/planning/test_selection.py); `Observation.sanitized` of an already clean observation is a shallow
copy. "four builds" replays what the planner did before: a full validated copy of the observation for each
`sanitized` call and four `build_obstacles` calls. Observations come from the runner's own episode loop with the
planner driving. Thread CPU time per cycle, medians over alternating rounds; writes
bench/results/bench_obstacles.json with the machine.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from crowdfm import provenance
from crowdfm.eval.runner import simulate_episode
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.obstacles import build_obstacles
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.world import World, WorldConfig
from crowdfm.threads import set_torch_threads


def observations(world: str, cycles: int, seed: int) -> tuple[list[Observation], object]:
    """The first `cycles` observations `crowdfm` plans on in `world` (episode `seed`), and its config."""
    planner = make_planner("crowdfm")
    seen, plan = [], planner.plan

    def recording(obs):
        seen.append(obs)
        return plan(obs)

    planner.plan = recording
    config = WorldConfig()
    simulate_episode(World(load_scenario(world), replace(config, time_limit=cycles * config.control_dt)), planner, seed)
    return seen, planner.config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="freiburg_35")
    ap.add_argument("--cycles", type=int, default=80)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1001)
    args = ap.parse_args()
    set_torch_threads(1)
    seen, cfg = observations(args.world, args.cycles, args.seed)
    safety, proj = cfg.safety, cfg.projection
    sizes = ((cfg.guidance.max_points, None), (proj.num_static, proj.num_dynamic), (None, None), (None, None))

    def full_copy(obs: Observation) -> Observation:  # what sanitized() returned before: a validated copy
        return Observation(**{k: v.copy() for k, v in obs.as_dict().items()})

    def four_builds(obs: Observation) -> None:
        obs = full_copy(obs)
        for num_static, num_dynamic in sizes:
            build_obstacles(full_copy(obs), num_static, num_dynamic, ghost_radius=safety.ghost_radius)

    def once_and_cut(obs: Observation) -> None:
        everything = safety.obstacles(obs.sanitized())
        everything.nearest(*sizes[0])
        everything.nearest(*sizes[1])

    variants = {"four builds (before)": four_builds, "built once, cut (now)": once_and_cut}
    times = {name: [] for name in variants}
    for fn in variants.values():
        fn(seen[0])
    for _ in range(args.rounds):
        for name, fn in variants.items():
            start = time.thread_time()
            for obs in seen:
                fn(obs)
            times[name].append((time.thread_time() - start) / len(seen) * 1e3)
    medians = {name: float(np.median(t)) for name, t in times.items()}
    machine = provenance.machine()
    print(f"{args.world}, {len(seen)} observations, {args.rounds} rounds, thread CPU ms per cycle; "
          f"load {machine.get('load_average')}")
    for name, ms in medians.items():
        print(f"{name:24s} {ms:7.3f}")
    ratio = medians["built once, cut (now)"] / medians["four builds (before)"]
    print(f"now / before: {ratio:.2f}")
    out = Path(__file__).resolve().parent / "results" / "bench_obstacles.json"
    out.write_text(json.dumps({"machine": machine, "settings": vars(args), "ms_per_cycle": medians,
                               "ratio": ratio, "rounds": times}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
