"""Flow ODE solvers without retraining: quality against the 5-step Euler sampler and a 50-step reference, and cost.

    python bench/bench_solvers.py [--worlds plaza cumberland_35 freiburg_35 lobby_35] [--observations 40]
                                  [--data DIR] [--samples 200] [--solvers euler:5 heun:2 ab2:3:late ...]

Observations: with `--data`, a seeded subset of the expert dataset's validation split (`ExpertDataset`, the
episodes `crowdfm eval-flow` evaluates on); otherwise short closed-loop rollouts of `crowdfm` in each world
(every third cycle of episodes seed 0, 1, ..., `--observations` per world).

Each solver setting SOLVER:STEPS[:SCHEDULE] (`crowdfm.models.flow.SOLVERS`, `SCHEDULES`) draws K candidates per
observation through the registered planners themselves with the same noise (one torch seed per observation
shared by every setting), in two pipelines: `cfm-noguide` (the flow alone) and `crowdfm` (guidance +
projection, the `crowdfm` candidates). Per observation and pipeline, with `crowdfm.eval.flow_quality`'s metric
code and the planners' own collision-free test:

    collision_free, any_free, pairwise, modes      as in `crowdfm eval-flow`
    to_ref        mean over k of the mean waypoint distance of candidate k to candidate k of the reference setting
                  (euler:50, the same noise): the integration error, m
    to_base       the same against the shipped setting (euler:5), m
    ref_nearest   mean over candidates of the distance to the nearest reference candidate (distribution match), m
    best_of_k / mean_to_expert against the expert modes (only with --data)

and the median flow-stage time (ms, the planner's own clock) with the network evaluations (NFE). Prints the
means and writes bench/results/bench_solvers.json with the machine and load.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from crowdfm import provenance
from crowdfm.eval.flow_quality import _sample_seed, candidate_metrics
from crowdfm.models.flow import evaluations
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.crowdfm_planner import CrowdFMConfig
from crowdfm.trajectory import DEFAULT_BASIS, mean_waypoint_distance

ROOT = Path(__file__).resolve().parent
REFERENCE, BASE = "euler:50", "euler:5"
DEFAULT_SOLVERS = (BASE, REFERENCE, "euler:3", "euler:4", "euler:3:late", "euler:4:late", "ab2:3", "ab2:4",
                   "ab2:3:late", "midpoint:2", "heun:2", "heun:1", "midpoint:1")
PIPELINES = {"flow": "cfm-noguide", "guided+projected": "crowdfm"}


def parse_setting(text: str) -> dict:
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise SystemExit(f"a solver setting is SOLVER:STEPS[:SCHEDULE], got {text!r}")
    return {"solver": parts[0], "steps": int(parts[1]), "schedule": parts[2] if len(parts) == 3 else "uniform"}


def rollout_observations(world_name: str, count: int, every: int = 3, seed: int = 0) -> list[Observation]:
    """`count` observations from closed-loop episodes of crowdfm in `world_name` (every `every`-th cycle)."""
    from crowdfm.planning.controller import Controller
    from crowdfm.sim.scenario import load_scenario
    from crowdfm.sim.world import World, WorldConfig

    world = World(load_scenario(world_name), WorldConfig(time_limit=every * count * 0.1 / 2 + 1.0))
    planner = make_planner("crowdfm")
    out, episode = [], 0
    while len(out) < count:
        obs, outcome, step = world.reset(seed + episode), None, 0
        planner.reset()
        controller = Controller(robot=world.config.robot)
        while outcome is None and len(out) < count:
            if step % every == 0:
                out.append(obs)
            obs, outcome = world.step(*controller.command(planner.plan(obs)))
            step += 1
        episode += 1
    return out


def dataset_observations(data: str, samples: int, seed: int) -> list[tuple[Observation, torch.Tensor]]:
    from crowdfm.data.dataset import ExpertDataset
    from crowdfm.data.store import OBSERVATION_FIELDS

    dataset = ExpertDataset(data, split="val")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(dataset), size=min(samples, len(dataset)), replace=False))
    out = []
    for i in idx:
        item = dataset[int(i)]
        obs = Observation.from_dict({k: item[k].numpy() for k in OBSERVATION_FIELDS})
        out.append((obs, item["expert_coeffs"][item["expert_mask"]]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=["plaza", "cumberland_35", "freiburg_35", "lobby_35"])
    parser.add_argument("--observations", type=int, default=40, help="rollout observations per world")
    parser.add_argument("--data", default=None, help="expert dataset folder: use its validation split instead")
    parser.add_argument("--samples", type=int, default=200, help="validation samples with --data")
    parser.add_argument("--solvers", nargs="+", default=list(DEFAULT_SOLVERS), help="SOLVER:STEPS[:SCHEDULE]")
    parser.add_argument("--candidates", type=int, default=64, help="K")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(ROOT / "results" / "bench_solvers.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    settings = list(dict.fromkeys([BASE, REFERENCE, *args.solvers]))
    machine = provenance.machine()  # torch_threads: --threads
    if args.data:
        items = [("val", obs, experts) for obs, experts in dataset_observations(args.data, args.samples, args.seed)]
    else:
        items = [(w, obs, None) for w in args.worlds for obs in rollout_observations(w, args.observations, seed=args.seed)]
    print(f"{len(items)} observations ({'validation split of ' + args.data if args.data else ', '.join(args.worlds)}); "
          f"K = {args.candidates}; load {machine['load_average'][0]:.1f}", flush=True)
    planners = {(s, p): make_planner(name, num_samples=args.candidates, **parse_setting(s))
                for s in settings for p, name in PIPELINES.items()}
    for planner in planners.values():  # the first plan() traces the frozen U-Net: not timed
        planner.plan(items[0][1])
    cost = CrowdFMConfig().cost_function()
    per: dict[tuple[str, str], list[dict]] = {key: [] for key in planners}
    for index, (world, obs, experts) in enumerate(tqdm(items, desc="solvers", dynamic_ncols=True)):
        scene = cost.scene(obs.sanitized())
        for pipeline in PIPELINES:
            cands, ms = {}, {}
            for s in settings:
                planner = planners[(s, pipeline)]
                planner.generator.manual_seed(_sample_seed(args.seed, index))
                plan = planner.plan(obs)
                cands[s], ms[s] = torch.as_tensor(plan.candidates), plan.timings["flow"]
            pos = {s: DEFAULT_BASIS.positions_torch(c.float()) for s, c in cands.items()}  # (K, N, 2)
            for s in settings:
                m = candidate_metrics(cands[s], cands[REFERENCE] if experts is None else experts, cost, scene, 0.5)
                if experts is None:  # best-of-K against the reference's samples is not a quality: leave it out
                    m.pop("best_of_k"), m.pop("mean_to_expert")
                m["to_ref"] = float(mean_waypoint_distance(pos[s], pos[REFERENCE]).mean())
                m["to_base"] = float(mean_waypoint_distance(pos[s], pos[BASE]).mean())
                m["ref_nearest"] = float(mean_waypoint_distance(pos[s][:, None], pos[REFERENCE][None]).amin(1).mean())
                m["flow_ms"], m["world"] = ms[s], world
                per[(s, pipeline)].append(m)
    rows = []
    for (s, pipeline), ms in per.items():
        setting = parse_setting(s)
        row = {"setting": s, **setting, "pipeline": pipeline, "nfe": evaluations(setting["solver"], setting["steps"]),
               "observations": len(ms)}
        for key in ms[0]:
            if key == "world":
                continue
            values = [m[key] for m in ms]
            row[key] = float(np.median(values)) if key == "flow_ms" else float(np.mean(values))
        row["by_world"] = {w: {k: float(np.mean([m[k] for m in ms if m["world"] == w]))
                               for k in ("collision_free", "to_ref", "to_base")} for w in dict.fromkeys(m["world"] for m in ms)}
        rows.append(row)
    base = {r["pipeline"]: r for r in rows if r["setting"] == BASE}
    for r in rows:
        r["flow_ms_over_base"] = r["flow_ms"] / base[r["pipeline"]]["flow_ms"]
        r["collision_free_minus_base"] = r["collision_free"] - base[r["pipeline"]]["collision_free"]
    machine["load_average_end"] = provenance.load_average()
    header = (f"{'pipeline':<17} {'setting':<14} {'NFE':>3} {'coll.-free':>10} {'d base':>7} {'any free':>8} "
              f"{'to_ref m':>8} {'to_base m':>9} {'ref_near':>8} {'pairwise':>8} {'modes':>6} "
              + (f"{'best-of-K':>9} " if args.data else "") + f"{'flow ms':>8} {'/base':>6}")
    print(header)
    print("-" * len(header))
    for r in sorted(rows, key=lambda r: (r["pipeline"], r["nfe"], r["setting"])):
        print(f"{r['pipeline']:<17} {r['setting']:<14} {r['nfe']:>3} {r['collision_free']:>10.3f} "
              f"{r['collision_free_minus_base']:>+7.3f} {r['any_free']:>8.3f} {r['to_ref']:>8.3f} {r['to_base']:>9.3f} "
              f"{r['ref_nearest']:>8.3f} {r['pairwise']:>8.3f} {r['modes']:>6.2f} "
              + (f"{r['best_of_k']:>9.3f} " if args.data else "") + f"{r['flow_ms']:>8.1f} {r['flow_ms_over_base']:>6.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "observations": len(items), "source": args.data or args.worlds,
                               "candidates": args.candidates, "reference": REFERENCE, "base": BASE, "rows": rows},
                              indent=1) + "\n")
    print(f"distances in m; d base: collision-free minus {BASE}'s; flow ms: median flow stage (loaded machine: "
          f"upper bounds, compare the /base ratios); load {machine['load_average_end'][0]:.1f} at the end; wrote {out}")


if __name__ == "__main__":
    main()
