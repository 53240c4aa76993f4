"""Flow-model quality on the validation split (`crowdfm eval-flow`): are the K samples safe, expert-like, diverse?

For each validation sample the K candidates of three pipelines are drawn with the same noise (one seed per
sample), through the registered planners themselves, so what is measured is what the planners produce:

    no guidance             `cfm-noguide`   flow samples, lambda = 0
    guidance                `cfm`           flow samples with the collision-cost guidance
    guidance + projection   `crowdfm`       the guided samples after the PRIEST projection (the `crowdfm` pipeline)

and the stored expert modes are scored alike as a reference. Per sample and pipeline:

    collision_free  fraction of the K candidates that keep the safety model's "free" distance from every LiDAR
                    point and every pedestrian (constant-velocity prediction) over the horizon: the planners'
                    own test (`crowdfm.planning.selection.CostFunction.collision_free`)
    any_free        1 when at least one candidate is collision-free (the planner then reports safe=True)
    best_of_k       min over candidates and expert modes of the mean waypoint distance, m
    mean_to_expert  mean over candidates of the distance to the nearest expert mode, m
    pairwise        mean over candidate pairs of their mean waypoint distance, m (0 for a single candidate)
    modes           distinct modes: greedy clustering in candidate order, a candidate opens a new mode when its
                    mean waypoint distance to every mode opened so far is >= mode_radius
                    (`crowdfm.trajectory.greedy_modes`, as `cem.expert_modes` picks the expert's modes)

The table shows the means over samples; `out/flow_quality.json` holds them with the settings and the machine.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from crowdfm.data.dataset import ExpertDataset
from crowdfm.data.store import OBSERVATION_FIELDS
from crowdfm.errors import ConfigError, DataError
from crowdfm.io import write_json_atomic
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.crowdfm_planner import CrowdFMConfig
from crowdfm.planning.guidance import GuidanceConfig
from crowdfm.planning.selection import CostFunction, Scene
from crowdfm.provenance import machine
from crowdfm.trajectory import DEFAULT_BASIS, greedy_modes, mean_waypoint_distance

PIPELINES = {"no guidance": "cfm-noguide", "guidance": "cfm", "guidance + projection": "crowdfm"}
"""table row -> registered planner whose candidates it scores"""
EXPERT = "expert (data)"
METRICS = ("collision_free", "any_free", "best_of_k", "mean_to_expert", "pairwise", "modes")


def candidate_metrics(coeffs: torch.Tensor, experts: torch.Tensor, cost: CostFunction, scene: Scene,
                      mode_radius: float) -> dict[str, float]:
    """The module docstring's metrics of one sample's candidates.

    coeffs (K, 2, n+1) candidates and experts (M >= 1, 2, n+1) expert modes, ego frame; `scene` of the sample's
    observation (`cost.scene`), whose collision-free test is the planners'.
    """
    if len(coeffs) == 0 or len(experts) == 0:
        raise DataError(f"candidate_metrics needs >= 1 candidate and >= 1 expert mode, got {len(coeffs)} and {len(experts)}")
    positions = DEFAULT_BASIS.positions_torch(coeffs.float())  # (K, N, 2)
    expert_positions = DEFAULT_BASIS.positions_torch(experts.float())  # (M, N, 2)
    free = cost.collision_free(coeffs.float(), scene)[0]  # (K,)
    to_expert = mean_waypoint_distance(positions[:, None], expert_positions[None])  # (K, M)
    pairs = mean_waypoint_distance(positions[:, None], positions[None])  # (K, K)
    k = len(coeffs)
    return {
        "collision_free": float(free.float().mean()),
        "any_free": float(free.any()),
        "best_of_k": float(to_expert.min()),
        "mean_to_expert": float(to_expert.amin(dim=1).mean()),
        "pairwise": float(pairs.sum() / (k * (k - 1))) if k > 1 else 0.0,  # the diagonal is 0
        "modes": float(len(greedy_modes(positions, mode_radius))),
    }


def _sample_seed(seed: int, index: int) -> int:
    """A torch seed per (run seed, validation index): every pipeline draws the same noise for one sample."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, np.uint64)[0] >> 1)


def eval_flow(
    data: str,
    checkpoint: str | None = None,
    out: str | None = None,
    samples: int = 500,
    num_candidates: int = 64,
    steps: int = 5,
    seed: int = 0,
    guidance_scale: float = 100.0,
    guidance_at: str = "current",
    mode_radius: float = 0.5,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    progress: bool = True,
) -> dict:
    """Flow-model quality on the validation split of an expert dataset: a table, and out/flow_quality.json.

    Args:
        data: expert dataset folder (its validation split is used).
        checkpoint: flow checkpoint folder; None: the weights shipped in the package.
        out: folder for flow_quality.json; None: print only.
        samples: validation samples evaluated (a seeded random subset when the split is larger).
        num_candidates: K, candidates drawn per sample.
        steps: Euler steps of the flow ODE.
        seed: seed of the subset choice and of the noise (one torch seed per sample, shared by the pipelines).
        guidance_scale: lambda of the collision-cost guidance of the guided pipelines.
        guidance_at: where the sampler evaluates the guidance: "current" (the paper's) or "endpoint" (the sample the field predicts at tau = 1; for few-step flows).
        mode_radius: distance that separates two modes in the mode count, m.
        val_fraction: share of episodes held out (must match training to evaluate on unseen episodes).
        split_seed: seed of the train/validation split (must match training).
        progress: show a progress bar.
    """
    if not (isinstance(samples, int) and samples >= 1):
        raise ConfigError(f"samples must be an integer >= 1, got {samples!r}")
    if not (np.isfinite(mode_radius) and mode_radius > 0):
        raise ConfigError(f"mode_radius must be a positive distance, got {mode_radius!r}")
    dataset = ExpertDataset(data, split="val", val_fraction=val_fraction, seed=split_seed)
    if len(dataset) == 0:
        raise DataError(f"the validation split of {data} is empty (val_fraction={val_fraction})")
    rng = np.random.default_rng(seed)
    indices = np.sort(rng.choice(len(dataset), size=samples, replace=False)) if len(dataset) > samples else np.arange(len(dataset))

    common = {"checkpoint": checkpoint, "num_samples": num_candidates, "steps": steps}
    guided = {"guidance": GuidanceConfig(scale=guidance_scale, at=guidance_at)}
    planners = {row: make_planner(name, **common, **({} if name == "cfm-noguide" else guided))
                for row, name in PIPELINES.items()}
    cost = CrowdFMConfig().cost_function()  # every pipeline's cost function and safety model (the default)
    per_sample: dict[str, list[dict]] = {row: [] for row in [*PIPELINES, EXPERT]}
    plan_ms: dict[str, list[float]] = {row: [] for row in PIPELINES}
    for index in tqdm(indices, disable=not progress, desc="eval-flow", dynamic_ncols=True):
        item = dataset[int(index)]
        obs = Observation.from_dict({k: item[k].numpy() for k in OBSERVATION_FIELDS})
        experts = item["expert_coeffs"][item["expert_mask"]]  # (M, 2, n+1)
        scene = cost.scene(obs.sanitized())
        score = lambda c: candidate_metrics(c, experts, cost, scene, mode_radius)  # noqa: E731
        for row, planner in planners.items():
            planner.generator.manual_seed(_sample_seed(seed, int(index)))
            plan = planner.plan(obs)
            per_sample[row].append(score(torch.as_tensor(plan.candidates)))
            plan_ms[row].append(plan.timings["total"])
        per_sample[EXPERT].append(score(experts))

    summary = {row: {m: float(np.mean([s[m] for s in rows])) for m in METRICS} for row, rows in per_sample.items()}
    for row in PIPELINES:
        summary[row]["plan_ms_median"] = float(np.median(plan_ms[row]))
    result = {
        "data": str(data), "checkpoint": checkpoint, "split": "val", "samples": len(indices),
        "split_size": len(dataset), "num_candidates": num_candidates, "steps": steps, "seed": seed,
        "guidance": {"scale": guidance_scale, "at": guidance_at}, "safety": asdict(cost.safety), "mode_radius": mode_radius,
        "pipelines": PIPELINES, "summary": summary,
        "machine": machine(),
    }
    print(format_table(result))
    if out is not None:
        path = Path(out) / "flow_quality.json"
        write_json_atomic(path, result)
        print(f"wrote {path}")
    return result


def format_table(result: dict) -> str:
    """The summary as a text table (means over the evaluated samples)."""
    lines = [f"flow quality on {result['samples']} validation samples of {result['data']}: K = "
             f"{result['num_candidates']}, {result['steps']} Euler steps, guidance lambda = "
             f"{result['guidance']['scale']} at the {result['guidance'].get('at', 'current')} sample; means over samples",
             f"{'pipeline':<24} {'coll.-free':>10} {'any free':>8} {'best-of-K':>9} {'to expert':>9} "
             f"{'pairwise':>8} {'modes':>6} {'plan ms':>8}"]
    lines.append("-" * len(lines[-1]))
    for row, s in result["summary"].items():
        ms = f"{s['plan_ms_median']:>8.1f}" if "plan_ms_median" in s else f"{'-':>8}"
        near = f"{'-':>9} {'-':>9}" if row == EXPERT else f"{s['best_of_k']:>9.3f} {s['mean_to_expert']:>9.3f}"  # 0: itself
        lines.append(f"{row:<24} {s['collision_free']:>10.3f} {s['any_free']:>8.3f} {near} "
                     f"{s['pairwise']:>8.3f} {s['modes']:>6.2f} {ms}")
    lines.append("distances in m (mean waypoint distance); modes: greedy clusters at "
                 f"{result['mode_radius']} m; plan ms: median planner time (upper bound on a loaded machine)")
    return "\n".join(lines)
