"""PNG figures of evaluation results: option embeddings, skill-cluster tables and reconstruction overlays."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from sklearn.decomposition import PCA  # noqa: E402
from sklearn.manifold import TSNE  # noqa: E402


def embed_2d(z: np.ndarray, seed: int = 0) -> np.ndarray:
    """t-SNE of the options' z (PCA when there are too few points for t-SNE)."""
    if len(z) < 10:
        return PCA(n_components=2).fit_transform(z) if len(z) > 2 else np.pad(z[:, :2], ((0, 0), (0, max(0, 2 - z.shape[1]))))
    perplexity = float(min(30.0, (len(z) - 1) / 3))
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(z)


def plot_option_embedding(
    z: np.ndarray,
    labels: np.ndarray | None,
    path: str | Path,
    label_names: Sequence[str] | None = None,
    max_points: int = 2000,
    seed: int = 0,
) -> Path:
    """Scatter a 2-D embedding of one z per option, coloured by its true skill where known."""
    rng = np.random.default_rng(seed)
    keep = rng.permutation(len(z))[:max_points]
    z, labels = z[keep], (None if labels is None else labels[keep])
    xy = embed_2d(z.astype(np.float64), seed)
    fig, ax = plt.subplots(figsize=(6, 5))
    if labels is None:
        ax.scatter(xy[:, 0], xy[:, 1], s=6, alpha=0.7)
    else:
        for label in np.unique(labels):
            pick = labels == label
            name = label_names[label] if label_names is not None and label < len(label_names) else str(label)
            ax.scatter(xy[pick, 0], xy[pick, 1], s=6, alpha=0.7, label=name)
        ax.legend(fontsize=7, markerscale=2)
    ax.set_title(f"options' z ({'t-SNE' if len(z) >= 10 else 'PCA'}, {len(z)} options)")
    ax.set_xticks([])
    ax.set_yticks([])
    return _save(fig, path)


def plot_skill_clusters(
    true_labels: np.ndarray,
    clusters: np.ndarray,
    path: str | Path,
    label_names: Sequence[str] | None = None,
    title: str = "",
) -> Path:
    """Heat map of the per-step contingency table: each true skill's steps (rows) shared among the
    option clusters (columns; with primitives, the MAP types), as fractions of the row, the step
    counts written in. What NMI and ARI summarise: a column holding several rows is a cluster that
    merges skills, a row spread over columns a skill split among clusters."""
    true_labels, clusters = np.asarray(true_labels).ravel(), np.asarray(clusters).ravel()
    rows, cols = np.unique(true_labels), np.unique(clusters)
    counts = np.array([[np.sum((true_labels == r) & (clusters == c)) for c in cols] for r in rows])
    share = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * len(cols), 0.8 + 0.45 * len(rows)))
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(cols)):
            if counts[i, j]:
                ax.text(j, i, str(counts[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] > 0.6 else "black")
    ax.set_xticks(range(len(cols)), [str(c) for c in cols], fontsize=8)
    names = [label_names[r] if label_names is not None and r < len(label_names) else str(r) for r in rows]
    ax.set_yticks(range(len(rows)), names, fontsize=8)
    ax.set_xlabel("option cluster")
    ax.set_ylabel("true skill")
    ax.set_title(textwrap.fill(title or "steps of each true skill per option cluster", 60), fontsize=9)
    return _save(fig, path)


def plot_reconstructions(
    true_states: Sequence[np.ndarray],
    predicted_states: Sequence[np.ndarray],
    predicted_boundaries: Sequence[np.ndarray],
    true_boundaries: Sequence[np.ndarray] | None,
    path: str | Path,
    dims: int = 4,
) -> Path:
    """True (solid) vs reconstructed (dashed) states of a few trajectories, with boundaries."""
    rows = len(true_states)
    fig, axes = plt.subplots(rows, 1, figsize=(10, 2.4 * rows), squeeze=False)
    for k, ax in enumerate(axes[:, 0]):
        for d in range(min(dims, true_states[k].shape[1])):
            (line,) = ax.plot(true_states[k][:, d], lw=1.2)
            ax.plot(predicted_states[k][:, d], lw=1.2, ls="--", color=line.get_color())
        for t in predicted_boundaries[k]:
            ax.axvline(t, color="tab:red", lw=0.9, alpha=0.8)
        if true_boundaries is not None:
            for t in true_boundaries[k]:
                ax.axvline(t, color="k", lw=0.9, ls=":")
        ax.set_ylabel(f"traj {k}")
    axes[0, 0].set_title("solid: true, dashed: open-loop reconstruction; red: predicted, dotted: true boundaries")
    axes[-1, 0].set_xlabel("step")
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_boundary_posterior(
    marginals: Sequence[np.ndarray],
    predicted: Sequence[np.ndarray],
    true: Sequence[np.ndarray] | None,
    path: str | Path,
) -> Path:
    """Per trajectory: the posterior probability that an option starts at each step (the exact
    estimator's marginals), the MAP starts (dashed) and the true boundaries (grey bands)."""
    fig, axes = plt.subplots(len(marginals), 1, figsize=(9, 1.6 * len(marginals)), sharex=True, squeeze=False)
    for row, ax in enumerate(axes[:, 0]):
        ax.plot(np.arange(len(marginals[row])), marginals[row], color="C0", lw=1.2, label="p(option starts at t | τ)")
        for t in predicted[row]:
            ax.axvline(t, color="C3", ls="--", lw=1.0, label="MAP start" if t == predicted[row][0] else None)
        if true is not None:
            for t in true[row]:
                ax.axvspan(t - 0.5, t + 0.5, color="0.75", alpha=0.6, label="true boundary" if t == true[row][0] else None)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(f"traj {row}")
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
