"""A look at a stored dataset: a printed summary and a plot of one trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tvirl.data import contract as C
from tvirl.data.storage import DemonstrationDataset


def brief_summary(dataset: DemonstrationDataset) -> str:
    """The first lines of :func:`summary`: name, source, split sizes, lengths, dims, preprocessing."""
    meta = dataset.metadata
    _, lengths = dataset.episode_bounds
    q = np.percentile(lengths.numpy(), [0, 25, 50, 75, 100])
    lines = [
        f"dataset  {meta['name']}  ({dataset.data_path})",
        f"source   {meta['request']['source']}" + (f"  path={meta['request']['path']}" if meta["request"].get("path") else ""),
        f"trajectories {meta['num_trajectories']}  (train {len(meta['split']['train'])}, "
        f"test {len(meta['split']['test'])}), transitions {meta['num_transitions']}, tasks {meta['num_tasks']}",
        "length   min {:.0f}  q25 {:.0f}  median {:.0f}  q75 {:.0f}  max {:.0f}  (transitions)".format(*q),
        f"dims     observation {meta['observation_dim']}, action {meta['action_dim']}, context {meta['context_dim']}",
        "preprocessing " + (" -> ".join(p["name"] for p in meta["preprocessing"]) or "none"),
    ]
    if meta["source_info"].get("clip_frames_auto"):
        lines.append(f"clipped  every trial cut into clips of {meta['source_info']['clip_frames']} frames "
                     "(fewer trials than data.params.min_trajectories)")
    return "\n".join(lines)


def summary(dataset: DemonstrationDataset) -> str:
    """Trajectories, length distribution, dims, train statistics, skills and provenance."""
    meta = dataset.metadata
    names = meta["source_info"].get("observation_names") or [
        f"s{i}" for i in range(meta["observation_dim"])
    ]
    stats = meta["train_statistics"]
    lines = [
        brief_summary(dataset),
        "train statistics (after preprocessing):",
        f"  {'dim':<14}{'obs mean':>10}{'obs std':>10}{'act mean':>10}{'act std':>10}",
    ]
    act_names = names if meta["action_dim"] == meta["observation_dim"] else [f"a{i}" for i in range(meta["action_dim"])]
    for i in range(max(meta["observation_dim"], meta["action_dim"])):
        obs = (stats["observation"]["mean"][i], stats["observation"]["std"][i]) if i < meta["observation_dim"] else (np.nan, np.nan)
        act = (stats["action"]["mean"][i], stats["action"]["std"][i]) if i < meta["action_dim"] else (np.nan, np.nan)
        label = names[i] if i < len(names) else act_names[i]
        lines.append(f"  {label:<14}{obs[0]:>10.3f}{obs[1]:>10.3f}{act[0]:>10.3f}{act[1]:>10.3f}")
    if meta["has_skills"]:
        ids = dataset.data[C.SKILL_ID]
        counts = np.bincount(np.asarray(ids))
        skills = meta["source_info"].get("skills") or [str(i) for i in range(len(counts))]
        boundaries = int(np.asarray(dataset.data[C.SKILL_BOUNDARY]).sum())
        lines.append(f"skills   {boundaries} boundaries; steps per skill: " + ", ".join(
            f"{skills[i] if i < len(skills) else i}={c}" for i, c in enumerate(counts)))
    if meta["skipped"]:
        lines.append(f"skipped  {len(meta['skipped'])} bad demos:")
        lines += [f"  {s}" for s in meta["skipped"]]
    return "\n".join(lines)


def plot_trajectory(dataset: DemonstrationDataset, episode: int, path: str | Path) -> Path:
    """Save a PNG of one trajectory's states over time, with its true skill boundaries."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not 0 <= episode < dataset.metadata["num_trajectories"]:
        raise IndexError(f"episode {episode} out of range [0, {dataset.metadata['num_trajectories']})")
    starts, lengths = dataset.episode_bounds
    rows = dataset.data[int(starts[episode]) : int(starts[episode] + lengths[episode])]
    states = np.concatenate([np.asarray(rows[C.OBSERVATION]), np.asarray(rows[C.NEXT, C.OBSERVATION][-1:])])
    names = dataset.metadata["source_info"].get("observation_names") or [f"s{i}" for i in range(states.shape[1])]
    fig, ax = plt.subplots(figsize=(10, 4))
    for i in range(states.shape[1]):
        ax.plot(states[:, i], label=names[i] if i < len(names) else f"s{i}", lw=1.2)
    if dataset.metadata["has_skills"]:
        skills = dataset.metadata["source_info"].get("skills")
        ids = np.asarray(rows[C.SKILL_ID])
        for t in np.flatnonzero(np.asarray(rows[C.SKILL_BOUNDARY])):
            ax.axvline(t, color="k", ls="--", lw=0.8)
        for start in np.concatenate([[0], np.flatnonzero(np.asarray(rows[C.SKILL_BOUNDARY]))]):
            label = skills[ids[start]] if skills else str(ids[start])
            ax.text(start + 0.5, ax.get_ylim()[1], label, va="top", fontsize=8)
    ax.set_xlabel("step")
    ax.set_ylabel("state (stored units)")
    ax.set_title(f"{dataset.dataset_id}: trajectory {episode}")
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
