"""Learning-curve figures: evaluation reward and success rate against env steps."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_learning_curves(runs: dict[str, list[list[dict]]], path: str | Path, title: str = "") -> Path:
    """One line per label (mean over its runs, ± std band); each run is a metrics history
    (dicts with ``frames``, ``eval/reward``, ``eval/success_rate``)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for label, histories in runs.items():
        histories = [h for h in histories if h]
        if not histories:
            continue
        n = min(len(h) for h in histories)
        frames = np.array([r["frames"] for r in histories[0][:n]])
        for ax, key in zip(axes, ("eval/reward", "eval/success_rate")):
            values = np.array([[r[key] for r in h[:n]] for h in histories])
            mean, std = values.mean(0), values.std(0)
            ax.plot(frames, mean, label=f"{label} ({len(histories)})")
            ax.fill_between(frames, mean - std, mean + std, alpha=0.2)
    for ax, name in zip(axes, ("evaluation reward", "success rate")):
        ax.set_xlabel("env steps")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
