"""Human-likeness (HLP, paper IV) of trajectory selectors on real human walking (`crowdfm hlp`).

    hlp(human=("biwi_eth.txt", ...), out="runs/hlp", flow="runs/flow", leave_one_out=True)

HLP(P_c, P_h) = mean over the N sample times of ||P_c(t) - P_h(t)||_2 (metres, open loop, ego frame) between
a chosen trajectory P_c and what the person did, P_h; lower is more human-like. Per scene (recording
location, `crowdfm.data.human.scene_name`) we report the mean over its samples of:

    scorer             the learned scorer's choice
    cost               the cost function's choice: J of the planner configuration `candidates.planner` (default:
                       `crowdfm`'s), the one that made the candidates
    constant_velocity  the person's current velocity extrapolated over the horizon (no candidates)
    best_of_k          the candidate closest to the person: the floor any selector of these candidates reaches
    scorer_without_rule (not in the bar chart) the scorer's top candidate among all K, without the planners' rule

Scorer and cost choose as the `crowdfm` planners do (`crowdfm.planning.selection.free_first`): collision-free
candidates first (against every point and pedestrian predicted at constant velocity, by that planner's safety
model), then by score. Candidates, the cost function and the scorer all work in each sample's speed-scaled world,
in which the person walks at the robot's speed (`crowdfm.train.candidates`, "Human speed"): the cost function is the planner's,
unchanged, and so is its reference speed there. Every selector picks from the same cached candidate sets (the
flow, guidance and projection), so the comparison is fair; distances are reported in metres of the real world.

Scorer: `--leave-one-out` trains one scorer per scene on the other scenes (in OUT/loo/SCENE, with the settings
`--train.*`, 1000 steps by default) and measures it on that scene only, never tuning on the scene reported. Otherwise `--checkpoint DIR`,
or the shipped scorer (trained on every scene in ../shared/data/human/, so only new files are a fair test).

Writes OUT/hlp.json {"scenes": {NAME: {"samples": n, "scorer": m, "cost": m, "constant_velocity": m,
"best_of_k": m}}, "settings": {...}} and the grouped bar chart OUT/hlp.png. Cite Pellegrini et al. (ICCV 2009,
ETH) and Lerner et al. (2007, UCY) with any result on these data.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.io import atomic_write
from crowdfm.models.checkpoint import WEIGHTS_FILE
from crowdfm.models.scorer import Scorer
from crowdfm.models.scorer_checkpoint import load_scorer
from crowdfm.paths import WEIGHTS_DIR
from crowdfm.planning.selection import free_first
from crowdfm.train.candidates import CandidateConfig, CandidateSet, attach_history, cost_and_free, load_candidates, load_flow
from crowdfm.train.scorer import TrainScorerConfig, fit_scorer, selector_logits
from crowdfm.trajectory import DEFAULT_BASIS, mean_waypoint_distance

SELECTORS = ("scorer", "cost", "constant_velocity", "best_of_k")
"""the columns of a scene's row, in the bar chart's order"""


@torch.no_grad()
def scorer_logits(scorer: Scorer, cands: CandidateSet, batch_size: int = 128) -> np.ndarray:
    """Logits (S, K) of the scorer on every sample's candidates."""
    scorer.eval()
    out = []
    for start in range(0, len(cands), batch_size):
        idx = np.arange(start, min(len(cands), start + batch_size))
        xi = torch.as_tensor(cands.candidates[idx])
        out.append(selector_logits(scorer, cands.inputs(idx), xi, cands.history_batch(idx)).numpy())
    return np.concatenate(out)


def scene_hlp(cands: CandidateSet, scorer: Scorer, J: np.ndarray) -> dict:
    """One scene's row: samples and the mean HLP of each selector (see the module docstring); J (S, K) the cost
    function and `cands.free` the collision-free candidates (`cost_and_free`)."""
    dist = np.concatenate([mean_waypoint_distance(DEFAULT_BASIS.positions(cands.candidates[i:i + 256]),
                                                  cands.future[i:i + 256, None])
                           for i in range(0, len(cands), 256)])  # (S, K), in slices: paths are (S, K, N, 2)
    dist = dist / cands.scale[:, None]  # the cache holds scaled worlds: metres of the real one
    ranks = {"scorer": -scorer_logits(scorer, cands), "cost": J}  # (S, K) each, lower is better
    picks = {name: free_first(rank, cands.free)[:, 0] for name, rank in ranks.items()}  # the planners' rule
    rows = np.arange(len(cands))
    top = ranks["scorer"].argmin(axis=1)  # (S,) without the rule
    constant = cands.observation["velocity"][:, None, :] * DEFAULT_BASIS.times[:, None]  # (S, N, 2)
    return {
        "samples": len(cands),
        "scorer": float(dist[rows, picks["scorer"]].mean()),
        "cost": float(dist[rows, picks["cost"]].mean()),
        "constant_velocity": float((mean_waypoint_distance(constant, cands.future) / cands.scale).mean()),
        "best_of_k": float(dist.min(axis=1).mean()),
        "scorer_without_rule": float(dist[rows, top].mean()),
    }


LOO_TRAINING = TrainScorerConfig(steps=1000, val_every=250, ckpt_every=500)
"""the leave-one-out scorers' training (`train-scorer`'s defaults, shorter)"""


def hlp(
    human: tuple[str, ...],
    out: str,
    checkpoint: str | None = None,
    flow: str | None = None,
    cache: str | None = None,
    leave_one_out: bool = False,
    train: TrainScorerConfig = LOO_TRAINING,
    candidates: CandidateConfig = CandidateConfig(),
    progress: bool = True,
) -> dict:
    """Human-likeness (HLP) of the scorer, the cost function, constant velocity and the best of K, per scene.

    Args:
        human: ETH/UCY trajectory files (tab-separated frame, id, x, y).
        out: output folder (hlp.json, hlp.png; cache/ and loo/ unless told otherwise).
        checkpoint: scorer checkpoint folder (default: the shipped scorer); not with --leave-one-out.
        flow: flow checkpoint folder that makes the candidates (default: the shipped one).
        cache: candidate cache folder (default: OUT/cache), shared with train-scorer when pointed at its cache.
        leave_one_out: per scene, train a scorer on the other scenes and measure it on this one.
        train: leave-one-out: each scorer's training, as `crowdfm train-scorer --train.*` (val_fraction of the
            training scenes' people held out for validation).
        candidates: how the candidates are made, and the cost function of the "cost" column: the crowdfm
            planner (default: crowdfm's) and the human samples (stride, speeds), as `crowdfm train-scorer`.
        progress: show progress bars.
    """
    if leave_one_out and checkpoint is not None:
        raise ConfigError("pass either --checkpoint or --leave-one-out, not both")
    out_dir = Path(out)
    flow_model, fingerprint = load_flow(flow)
    cands = load_candidates(tuple(human), flow_model, fingerprint, candidates, cache or out_dir / "cache", progress)
    scenes = list(dict.fromkeys(cands.scene.tolist()))  # in file order
    J, cands.free = cost_and_free(cands, candidates.planner.cost_function())  # the planner's cost and safety
    table = {}

    def with_history(config) -> None:  # the past, for a scorer that sees it (read from the files: cheap)
        if config.history:
            attach_history(cands, tuple(human), candidates, config.past_times)

    if leave_one_out:
        with_history(train.model)
        if len(scenes) < 2:
            raise ConfigError(f"leave-one-out needs files of at least two scenes, got only {scenes}")
        for scene in scenes:
            held_out = cands.scene == scene
            train_set, val_set = cands.subset(~held_out).split_by_person(train.val_fraction)
            meta = {"flow": fingerprint, "scenes": sorted(set(train_set.scene.tolist())), "held_out": scene}
            scorer = fit_scorer(train_set, val_set, out_dir / "loo" / scene, train, flow_model, meta=meta,
                                progress=progress).scorer
            table[scene] = scene_hlp(cands.subset(held_out), scorer, J[held_out])
    else:
        directory = Path(checkpoint) if checkpoint else WEIGHTS_DIR / "scorer"
        if not (directory / WEIGHTS_FILE).exists():
            raise CheckpointError(f"no scorer weights in {directory}" +
                                  ("" if checkpoint else " (the package ships none yet)") +
                                  "; train one with `crowdfm train-scorer`, or use --leave-one-out")
        scorer = load_scorer(directory)
        with_history(scorer.config)
        for scene in scenes:
            rows = cands.scene == scene
            table[scene] = scene_hlp(cands.subset(rows), scorer, J[rows])
    result = {"scenes": table, "settings": {
        "flow": fingerprint, "scorer": "leave-one-out" if leave_one_out else str(checkpoint or WEIGHTS_DIR / "scorer"),
        "files": [Path(p).stem for p in human], "candidates": asdict(candidates),
        **({"training": asdict(train)} if leave_one_out else {}),
        "selection": "collision-free first, then by score (as the crowdfm planners)"}}
    result = json.loads(json.dumps(result))  # what hlp.json holds (tuples as lists)
    atomic_write(out_dir / "hlp.json", lambda p: p.write_text(json.dumps(result, indent=2) + "\n"))
    plot_hlp(table, out_dir / "hlp.png")
    return result


def plot_hlp(table: dict, path: Path) -> None:
    """The paper's grouped bar chart: per scene, the HLP of each selector (scorer blue, cost orange)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"scorer": "tab:blue", "cost": "tab:orange", "constant_velocity": "tab:gray", "best_of_k": "white"}
    labels = {"scorer": "learned scorer", "cost": "cost function", "constant_velocity": "constant velocity",
              "best_of_k": "best of K (floor)"}
    scenes = list(table)
    x = np.arange(len(scenes))
    width = 0.8 / len(SELECTORS)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(scenes) + 2), 4))
    for j, name in enumerate(SELECTORS):
        values = [table[s][name] for s in scenes]
        bars = ax.bar(x + (j - (len(SELECTORS) - 1) / 2) * width, values, width, color=colors[name],
                      edgecolor="black", hatch="//" if name == "best_of_k" else None, label=labels[name])
        ax.bar_label(bars, fmt="%.2f", fontsize=7)
    ax.set_xticks(x, [f"{s}\n(n={table[s]['samples']})" for s in scenes])
    ax.set(ylabel="HLP (m), lower is more human-like", title="human-likeness on ETH/UCY")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)
