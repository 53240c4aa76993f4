"""`crowdfm inspect-data DIR`: what an expert dataset holds, in numbers and pictures.

Prints the sample / episode / shard counts, a per-world breakdown and text histograms of the robot speed, the
best expert trajectory's path length and the number of expert modes per sample; writes ``summary.json``,
``histograms.png`` and ``samples.png`` (a grid of random samples: LiDAR points, pedestrians with velocity
arrows, the subgoal and every expert trajectory, best in bold) to the output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import tyro

from crowdfm.data.store import ShardStore
from crowdfm.errors import ConfigError
from crowdfm.trajectory import BernsteinBasis

HIST_BINS = 10


def load_columns(root: str | Path, verify: bool = True) -> dict[str, np.ndarray]:
    """Every shard of the dataset at `root`, concatenated: field -> (S, *shape)."""
    store = ShardStore(root)
    shards = [store.load(s, verify=verify) for s in store.shards]
    if not shards:
        return {}
    return {name: np.concatenate([c[name] for c in shards]) for name in shards[0]}


def path_lengths(coeffs: np.ndarray, basis: BernsteinBasis) -> np.ndarray:
    """coeffs (S, 2, n+1) -> (S,) arc length of each trajectory over the horizon (sum of segment lengths)."""
    pos = basis.positions(coeffs.astype(np.float64))  # (S, N, 2)
    return np.linalg.norm(np.diff(pos, axis=1), axis=-1).sum(axis=1)


def summarize(columns: dict[str, np.ndarray], num_shards: int = 0, basis: BernsteinBasis | None = None) -> dict:
    """Counts, per-world breakdown and the raw per-sample statistics that the histograms show."""
    if not columns:
        return {"samples": 0, "episodes": 0, "shards": num_shards, "worlds": {}, "stats": {}}
    basis = basis or BernsteinBasis(order=columns["expert_coeffs"].shape[-1] - 1)
    worlds, seeds = columns["world"], columns["seed"]
    per_world = {}
    for w in sorted(set(worlds.tolist())):
        sel = worlds == w
        per_world[w] = {"samples": int(sel.sum()), "episodes": len(set(seeds[sel].tolist()))}
    modes = columns["expert_mask"].sum(axis=1)  # (S,)
    stats = {
        "speed": np.linalg.norm(columns["velocity"], axis=1),
        "path_length": path_lengths(columns["expert_coeffs"][:, 0], basis),
        "modes": modes.astype(float),
    }
    executors = {e: int((columns["executor"] == e).sum()) for e in sorted(set(columns["executor"].tolist()))}
    return {
        "samples": len(worlds),
        "episodes": len(set(zip(worlds.tolist(), seeds.tolist()))),
        "shards": num_shards,
        "worlds": per_world,
        "executors": executors,
        "stats": stats,
    }


def text_histogram(values: np.ndarray, bins: int = HIST_BINS, width: int = 40) -> list[str]:
    """Lines `lo .. hi | ##### count` of a histogram of `values` (S,)."""
    counts, edges = np.histogram(values, bins=bins)
    top = max(int(counts.max()), 1)
    return [f"{lo:8.3f} .. {hi:8.3f} | {'#' * round(width * c / top):<{width}} {c}"
            for lo, hi, c in zip(edges[:-1], edges[1:], counts)]


def report_lines(summary: dict) -> list[str]:
    lines = [f"samples {summary['samples']}  episodes {summary['episodes']}  shards {summary['shards']}"]
    if not summary["samples"]:
        return lines
    lines.append("per world:")
    lines += [f"  {w:<28} samples {d['samples']:>7}  episodes {d['episodes']:>5}" for w, d in summary["worlds"].items()]
    lines.append("executors: " + ", ".join(f"{e} {n}" for e, n in summary["executors"].items()))
    titles = {"speed": "robot speed (m/s)", "path_length": "best expert path length (m)", "modes": "expert modes per sample"}
    for key, title in titles.items():
        v = summary["stats"][key]
        lines.append(f"{title}: mean {v.mean():.3f}  min {v.min():.3f}  max {v.max():.3f}")
        bins = np.arange(0.5, v.max() + 1.0) if key == "modes" else HIST_BINS
        lines += ["  " + s for s in text_histogram(v, bins=bins)]
    return lines


def plot_histograms(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, (key, label) in zip(axes, [("speed", "robot speed (m/s)"), ("path_length", "best path length (m)"), ("modes", "modes per sample")]):
        v = summary["stats"][key]
        ax.hist(v, bins=np.arange(0.5, v.max() + 1.0) if key == "modes" else 20, color="tab:blue", edgecolor="white")
        ax.set_xlabel(label)
        ax.set_ylabel("samples")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_samples(columns: dict[str, np.ndarray], indices: np.ndarray, path: Path, basis: BernsteinBasis) -> None:
    """A grid of samples (ego frame): points, pedestrians with velocity arrows, subgoal, expert trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = int(np.ceil(np.sqrt(len(indices))))
    rows = int(np.ceil(len(indices) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, i in zip(axes.ravel(), indices):
        ax.set_axis_on()
        pts = columns["points"][i][columns["points_mask"][i]]  # (n, 2)
        peds = columns["peds"][i][columns["peds_mask"][i]]  # (m, 4)
        ax.scatter(pts[:, 0], pts[:, 1], s=4, c="k")
        ax.scatter(peds[:, 0], peds[:, 1], s=40, c="tab:orange")
        ax.quiver(peds[:, 0], peds[:, 1], peds[:, 2], peds[:, 3], color="tab:orange", angles="xy", scale_units="xy", scale=1)
        trajs = basis.positions(columns["expert_coeffs"][i][columns["expert_mask"][i]].astype(np.float64))  # (K, N, 2)
        for k, t in enumerate(trajs):
            ax.plot(t[:, 0], t[:, 1], lw=2.5 if k == 0 else 1.0, c="tab:green" if k == 0 else "tab:blue")
        sg = columns["subgoal"][i]
        ax.plot(sg[0], sg[1], "r*", ms=10)
        ax.plot(0, 0, "ks", ms=5)
        ax.set_xlim(-3, 7)
        ax.set_ylim(-5, 5)
        ax.set_aspect("equal")
        ax.set_title(f"{columns['world'][i]} s{columns['seed'][i]} t{columns['step'][i]}", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def inspect_data(root: tyro.conf.Positional[str], out: str | None = None, grid: int = 16, seed: int = 0, verify: bool = True) -> dict:
    """Summarise an expert dataset and plot random samples.

    Args:
        root: dataset folder (manifest.json and shards).
        out: folder for summary.json, histograms.png and samples.png (default: ROOT/inspect).
        grid: number of random samples in samples.png.
        seed: seed of the random choice of plotted samples.
        verify: check every shard's sha256 against the manifest.
    """
    if grid < 1:
        raise ConfigError(f"grid must be >= 1, got {grid!r}")
    store = ShardStore(root)
    columns = load_columns(root, verify=verify)
    summary = summarize(columns, num_shards=len(store.shards))
    print("\n".join(report_lines(summary)))
    out_dir = Path(out) if out is not None else Path(root) / "inspect"
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = {k: {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())} for k, v in summary["stats"].items()}
    (out_dir / "summary.json").write_text(json.dumps({**summary, "stats": stats}, indent=1))
    if summary["samples"]:
        basis = BernsteinBasis(order=columns["expert_coeffs"].shape[-1] - 1)
        plot_histograms(summary, out_dir / "histograms.png")
        rng = np.random.default_rng(seed)
        indices = rng.choice(summary["samples"], size=min(grid, summary["samples"]), replace=False)
        plot_samples(columns, np.sort(indices), out_dir / "samples.png", basis)
        print(f"wrote {out_dir / 'summary.json'}, {out_dir / 'histograms.png'}, {out_dir / 'samples.png'}")
    return summary
