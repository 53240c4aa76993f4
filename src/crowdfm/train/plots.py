"""The trainers' curves, written beside each checkpoint: `loss.png` of the flow, `curves.png` of the scorer."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crowdfm.io import atomic_write


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _train_loss(ax, train: list[float]) -> None:
    """The training loss per step, raw (faint) and as a moving average over a fiftieth of the run."""
    train = np.asarray(train)
    steps = np.arange(1, len(train) + 1)
    ax.plot(steps, train, color="tab:blue", alpha=0.25, lw=0.8)
    window = max(1, len(train) // 50)
    if len(train) >= window:
        ax.plot(steps[window - 1:], np.convolve(train, np.ones(window) / window, mode="valid"), color="tab:blue",
                label="train")


def _save(plt, fig, path: Path) -> None:
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)


def plot_flow_history(history: dict, path: Path) -> None:
    """Training loss and validation CFM loss ({"train": [...], "val": [[step, loss], ...]}) against step, a PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    _train_loss(ax, history["train"])
    if history["val"]:
        val = np.asarray(history["val"])
        ax.plot(val[:, 0], val[:, 1], "o-", color="tab:orange", label="val")
    ax.set(xlabel="step", ylabel="CFM loss", yscale="log", title="flow training")
    ax.legend()
    _save(plt, fig, path)


def plot_scorer_history(history: dict, path: Path) -> None:
    """Loss (train, val), validation accuracy and validation HLP (with the best-of-K floor) against step, a PNG."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    _train_loss(axes[0], history["train"])
    val = history["val"]
    if val:
        at = [v["step"] for v in val]
        axes[0].plot(at, [v["loss"] for v in val], "o-", color="tab:orange", label="val")
        axes[1].plot(at, [v["accuracy"] for v in val], "o-", color="tab:orange")
        axes[2].plot(at, [v["hlp"] for v in val], "o-", color="tab:orange", label="scorer's top choice")
        axes[2].plot(at, [v["best_of_k"] for v in val], "--", color="black", label="best of K (floor)")
        axes[2].legend()
    axes[0].set(xlabel="step", ylabel="loss", title="scorer loss")
    axes[0].legend()
    axes[1].set(xlabel="step", ylabel="accuracy", title="val: top logit = closest candidate")
    axes[2].set(xlabel="step", ylabel="HLP (m)", title="val: human-likeness")
    _save(plt, fig, path)


def plot_crowdsurfer_history(history: dict, path: Path) -> None:
    """CrowdSurfer's two stages ({"vqvae": {"train": [...], "val": [{"step", "position_mse", "perplexity", ...}]},
    "prior": {"train": [...], "val": [{"step", "nll"}]}}): VQ-VAE loss, codebook perplexity, prior loss; a PNG."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    vq, prior = history["vqvae"], history["prior"]
    if vq["train"]:
        _train_loss(axes[0], vq["train"])
    if vq["val"]:
        at = [v["step"] for v in vq["val"]]
        axes[0].plot(at, [v["position_mse"] for v in vq["val"]], "o-", color="tab:orange", label="val")
        axes[1].plot(at, [v["perplexity"] for v in vq["val"]], "o-", color="tab:orange")
    if prior["train"]:
        _train_loss(axes[2], prior["train"])
    if prior["val"]:
        axes[2].plot([v["step"] for v in prior["val"]], [v["nll"] for v in prior["val"]], "o-", color="tab:orange",
                     label="val")
    axes[0].set(xlabel="step", ylabel="position MSE (m^2)", yscale="log", title="VQ-VAE")
    axes[1].set(xlabel="step", ylabel="perplexity", title="val: codebook usage")
    axes[2].set(xlabel="step", ylabel="cross-entropy (nats / code)", title="prior")
    for ax in (axes[0], axes[2]):
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    _save(plt, fig, path)
