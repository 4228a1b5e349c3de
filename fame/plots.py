"""The paper's analyses as pictures: training curves, gate-weight heatmaps and a t-SNE of features."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on a robot PC or a CI runner
import matplotlib.pyplot as plt
import numpy as np


def training_curves(
    curves: dict[str, list[list[tuple[float, float]]]],
    path: str | Path,
    ylabel: str = "average success rate",
    title: str = "",
    ylim: tuple[float, float] | None = (-0.02, 1.02),
    logy: bool = False,
) -> Path:
    """One line per method: mean over seeds, min-max spread shaded; curves[label] = one [(epoch, y)] per seed."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, runs in curves.items():
        epochs = sorted({e for run in runs for e, _ in run})
        ys = np.array([[dict(run).get(e, np.nan) for e in epochs] for run in runs], dtype=float)
        mean = np.nanmean(ys, axis=0)
        ax.plot(epochs, mean, marker="o", label=f"{label} ({len(runs)} seed{'s' * (len(runs) > 1)})")
        if len(runs) > 1:
            ax.fill_between(epochs, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), alpha=0.2)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    return _save(fig, path)


def success_curves(
    curves: dict[str, list[tuple[float, int, int]]], path: str | Path, xlabel: str = "training (min)", title: str = ""
) -> Path:
    """Success against training, one line per policy with its 95 % Wilson interval as error bars;
    curves[label] = [(x, successes, episodes), ...]."""
    from fame.stats import wilson_interval

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for label, points in curves.items():
        x = np.array([p[0] for p in points], dtype=float)
        rate = np.array([p[1] / p[2] for p in points])
        lo, hi = np.array([wilson_interval(k, n) for _, k, n in points]).T
        ax.errorbar(x, rate, yerr=[rate - lo, hi - rate], marker="o", capsize=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (95 % Wilson interval)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)  # below: never over a point
    ax.set_title(title, fontsize=9)
    return _save(fig, path)


def gate_heatmap(
    weights: np.ndarray, experts: Sequence[str], columns: Sequence[str], path: str | Path, title: str = "gate weights"
) -> Path:
    """weights (K experts, C columns), e.g. the mean gate weight of each expert in each test environment."""
    weights = np.asarray(weights, dtype=float)
    fig, ax = plt.subplots(figsize=(1.2 * len(columns) + 2.5, 0.6 * len(experts) + 1.5))
    im = ax.imshow(weights, cmap="viridis", vmin=0.0, vmax=max(1e-6, float(np.nanmax(weights))), aspect="auto")
    ax.set_xticks(range(len(columns)), columns, rotation=30, ha="right", rotation_mode="anchor")
    ax.set_yticks(range(len(experts)), experts)
    for (r, c), v in np.ndenumerate(weights):
        ax.text(c, r, f"{v:.2f}", ha="center", va="center", color="white" if v < 0.6 * np.nanmax(weights) else "black")
    fig.colorbar(im, ax=ax, fraction=0.05)
    ax.set_title(title)
    return _save(fig, path)


def tsne_scatter(groups: dict[str, dict[str, np.ndarray]], path: str | Path, seed: int = 0) -> Path:
    """One panel per feature kind (e.g. encoder f' and MoE f); groups[panel][trajectory label] = features (T, D)."""
    from sklearn.manifold import TSNE

    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 4.5), squeeze=False)
    for ax, (panel, trajectories) in zip(axes[0], groups.items()):
        labels = list(trajectories)
        x = np.concatenate([trajectories[k] for k in labels])
        perplexity = float(max(2, min(30, (len(x) - 1) // 3)))
        emb = TSNE(n_components=2, perplexity=perplexity, random_state=seed, init="pca").fit_transform(x)
        start = 0
        for k in labels:
            n = len(trajectories[k])
            ax.scatter(
                emb[start : start + n, 0],
                emb[start : start + n, 1],
                s=12,
                label=k,
                c=np.arange(n),
                cmap="viridis" if k == labels[0] else "autumn",
            )
            start += n
        ax.set_title(f"{panel} (shade: time step)")
        ax.legend(fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
