"""CrowdSurfer model quality on the validation split (`crowdfm eval-crowdsurfer`), beside `crowdfm eval-flow`'s.

For each checkpoint (the shipped one by default; `--compare` adds others, e.g. a factorised prior trained against
the same VQ-VAE with `crowdfm train-crowdsurfer --factorised --vqvae-from ...`):

    VQ-VAE      over every valid expert mode of the split: position MSE (m^2) and mean waypoint distance (m) of
                the reconstruction, codebook perplexity (exp of the entropy of code usage: the codes in effective
                use, of 64) and the number of codes used
    prior       cross-entropy of the expert codes given the observation (nats per code; ln 64 = 4.16 is uniform)
    candidates  on `samples` validation samples (a seeded subset), K draws of the prior decoded by the VQ-VAE,
                before and after the PRIEST projection of the `crowdsurfer` planner, scored as `eval-flow` scores
                the flow's (`crowdfm.eval.flow_quality.candidate_metrics`: collision-free rate, any free, best-of-K,
                mean distance to the expert, pairwise distance, modes); every checkpoint draws with the same seed per
                sample. The history window of each sample comes from the dataset (`crowdfm.data.history`).

The tables print; `out/crowdsurfer_quality.json` holds them with the settings and the machine.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from crowdfm.data.history import load_split
from crowdfm.data.store import OBSERVATION_FIELDS
from crowdfm.errors import ConfigError
from crowdfm.eval.flow_quality import METRICS, _sample_seed, candidate_metrics
from crowdfm.io import write_json_atomic
from crowdfm.observation import Observation
from crowdfm.planning.crowdfm_planner import project_candidates
from crowdfm.planning.crowdsurfer_planner import (
    SHIPPED_CROWDSURFER,
    CrowdSurferConfig,
    CrowdSurferPlanner,
)
from crowdfm.provenance import machine
from crowdfm.train.crowdsurfer import ModeCodes, encode_modes, prior_nll, vqvae_metrics


def _label(planner: CrowdSurferPlanner, path: str) -> str:
    kind = "autoregressive" if planner.model.config.prior.autoregressive else "factorised"
    return f"{kind} ({Path(path).name})"


def eval_crowdsurfer(
    data: str,
    checkpoint: str | None = None,
    compare: tuple[str, ...] = (),
    out: str | None = None,
    samples: int = 200,
    num_candidates: int = 50,
    seed: int = 0,
    mode_radius: float = 0.5,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    progress: bool = True,
) -> dict:
    """CrowdSurfer model quality on the validation split: VQ-VAE reconstruction and perplexity, prior
    cross-entropy, candidates before and after the projection; a table, and out/crowdsurfer_quality.json.

    Args:
        data: expert dataset folder (its validation split is used).
        checkpoint: CrowdSurfer checkpoint folder; None: the weights shipped in the package.
        compare: further checkpoints measured on the same samples with the same seeds.
        out: folder for crowdsurfer_quality.json; None: print only.
        samples: validation samples whose candidates are scored (a seeded random subset when the split is larger).
        num_candidates: K, draws of the prior per sample.
        seed: seed of the subset choice and of the draws (one torch seed per sample, shared by the checkpoints).
        mode_radius: distance that separates two modes in the mode count, m.
        val_fraction: share of episodes held out (must match training).
        split_seed: seed of the train/validation split (must match training).
        progress: show a progress bar.
    """
    if not (isinstance(samples, int) and samples >= 1):
        raise ConfigError(f"samples must be an integer >= 1, got {samples!r}")
    if not (np.isfinite(mode_radius) and mode_radius > 0):
        raise ConfigError(f"mode_radius must be a positive distance, got {mode_radius!r}")
    paths = [checkpoint or str(SHIPPED_CROWDSURFER), *compare]
    planners = [CrowdSurferPlanner(CrowdSurferConfig(checkpoint=p, num_samples=num_candidates)) for p in paths]
    labels = [_label(p, path) for p, path in zip(planners, paths)]
    first = planners[0].model.config
    split = load_split(data, "val", first.history, first.occupancy, val_fraction=val_fraction, seed=split_seed,
                       progress=progress)
    for p, path in zip(planners[1:], paths[1:]):
        if p.model.config.history != first.history or p.model.config.occupancy != first.occupancy:
            raise ConfigError(f"checkpoint {path} sees another history or occupancy map than {paths[0]}")
    rng = np.random.default_rng(seed)
    indices = np.sort(rng.choice(len(split), size=samples, replace=False)) if len(split) > samples else np.arange(len(split))

    models: dict[str, dict] = {}
    modes = torch.as_tensor(split.all_modes()[0])
    for label, planner in zip(labels, planners):
        model = planner.model
        codes = ModeCodes(*encode_modes(model.vqvae, split), len(split))
        models[label] = {**vqvae_metrics(model.vqvae, modes),
                         "prior_nll": prior_nll(model, split, codes, len(split), 256, split_seed)}

    rows = [f"{label}: {stage}" for label in labels for stage in ("prior", "prior + projection")]
    per_sample: dict[str, list[dict]] = {row: [] for row in [*rows, "expert (data)"]}
    cost = planners[0].cost
    for index in tqdm(indices, disable=not progress, desc="eval-crowdsurfer", dynamic_ncols=True):
        obs = Observation.from_dict({k: split.observation[k][index] for k in OBSERVATION_FIELDS}).sanitized()
        experts = torch.as_tensor(split.coeffs[index][split.coeffs_mask[index]])  # (M, 2, n+1)
        scene = cost.scene(obs)
        inputs = split.inputs([index])
        for label, planner in zip(labels, planners):
            generator = torch.Generator().manual_seed(_sample_seed(seed, int(index)))
            raw = planner.model.sample(inputs, num_candidates, generator)[0]  # (K, 2, n+1)
            projected, _ = project_candidates(planner.projection, raw, obs, planner.config.safety)
            for stage, coeffs in (("prior", raw), ("prior + projection", projected)):
                per_sample[f"{label}: {stage}"].append(candidate_metrics(coeffs, experts, cost, scene, mode_radius))
        per_sample["expert (data)"].append(candidate_metrics(experts, experts, cost, scene, mode_radius))

    summary = {row: {m: float(np.mean([s[m] for s in values])) for m in METRICS} for row, values in per_sample.items()}
    result = {
        "data": str(data), "checkpoints": dict(zip(labels, paths)), "split": "val", "samples": len(indices),
        "split_size": len(split), "modes": len(modes), "num_candidates": num_candidates, "seed": seed,
        "mode_radius": mode_radius, "models": models, "summary": summary,
        "machine": machine(),
    }
    print(format_tables(result))
    if out is not None:
        path = Path(out) / "crowdsurfer_quality.json"
        write_json_atomic(path, result)
        print(f"wrote {path}")
    return result


def format_tables(result: dict) -> str:
    """The model table and the candidate table as text."""
    lines = [(f"CrowdSurfer on the validation split of {result['data']} ({result['split_size']} samples, "
              f"{result['modes']} expert modes)"),
             f"{'checkpoint':<40} {'pos. MSE m2':>11} {'recon. m':>8} {'perplexity':>10} {'codes':>5} {'prior nats':>10}"]
    lines.append("-" * len(lines[-1]))
    for label, m in result["models"].items():
        lines.append(f"{label:<40} {m['position_mse']:>11.4f} {m['distance']:>8.3f} {m['perplexity']:>10.2f} "
                     f"{m['codes_used']:>5d} {m['prior_nll']:>10.3f}")
    lines += ["", f"candidates on {result['samples']} validation samples, K = {result['num_candidates']}; means over samples",
              f"{'pipeline':<52} {'coll.-free':>10} {'any free':>8} {'best-of-K':>9} {'to expert':>9} {'pairwise':>8} {'modes':>6}"]
    lines.append("-" * len(lines[-1]))
    for row, s in result["summary"].items():
        near = f"{'-':>9} {'-':>9}" if row == "expert (data)" else f"{s['best_of_k']:>9.3f} {s['mean_to_expert']:>9.3f}"
        lines.append(f"{row:<52} {s['collision_free']:>10.3f} {s['any_free']:>8.3f} {near} {s['pairwise']:>8.3f} "
                     f"{s['modes']:>6.2f}")
    lines.append(f"distances in m (mean waypoint distance); modes: greedy clusters at {result['mode_radius']} m")
    return "\n".join(lines)
