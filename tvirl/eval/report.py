"""What a finished run prints: its metrics as a table, and the files it wrote."""

from __future__ import annotations

from pathlib import Path

# One line per metric that tvirl.eval.tvi.evaluate writes (docs/evaluation.md defines them exactly).
METRIC_NOTES: dict[str, str] = {
    "split": "the split scored (never trained on)",
    "num_trajectories": "held-out trajectories scored",
    "mean_option_length": "steps per option (q's MAP segmentation)",
    "options_per_trajectory": "options per held-out trajectory",
    "log_z_per_step": "held-out log Z per step: every segmentation and type summed out (higher fits better)",
    "reconstruction_mse": "open-loop MSE of pi's rollout from s_0 with q's z (lower is better)",
    "reconstruction_mse_median": "median over trajectories of the same",
    "high_level_reconstruction_mse": "open-loop MSE when eta also chooses every option",
    "high_level_options_per_trajectory": "options eta starts per trajectory",
    "high_level_boundary_f1_2": "boundary F1 (+-2 steps) of eta's own option starts",
    "high_level_boundary_f1_5": "boundary F1 (+-5 steps) of eta's own option starts",
    "boundary_tp": "predicted starts matched one-to-one to a true boundary",
    "boundary_fp": "predicted starts with no true boundary in tolerance",
    "boundary_fn": "true boundaries with no predicted start in tolerance",
    "boundary_precision": "tp / (tp + fp)",
    "boundary_recall": "tp / (tp + fn)",
    "boundary_f1": "2 tp / (2 tp + fp + fn), within +-boundary_tolerance steps",
    "boundary_tolerance": "steps a start may be off and still match",
    "boundary_offset_quartiles": "quartiles of (nearest predicted - true) step per true boundary",
    "boundary_by_transition": "per true transition a -> b: found within tolerance, median offset; false starts",
    "clustered_on": "what the clusters are: each option's MAP primitive type (amortised: k-means of z)",
    "nmi": "normalised mutual information of the option clusters (clustered_on) vs true skills",
    "ari": "adjusted Rand index of the same clusters",
    "train_minutes": "wall-clock training time",
    "updates": "optimiser steps",
}


def _flatten(metrics: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in metrics.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _format(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_format(v) for v in value) + "]"
    return str(value)


def transition_lines(report: dict) -> list[str]:
    """``boundary_by_transition`` (:func:`tvirl.eval.segmentation.boundaries_by_transition`) as lines:
    each true transition's share found and the median offset of its nearest predicted start, then
    the false starts by the skill they fall in."""
    transitions, tolerance = report["transitions"], report["tolerance"]
    width = max((len(k) for k in transitions), default=0)
    lines = [f"boundaries by true transition (found within +-{tolerance} steps; median offset of the nearest start):"]
    for key, t in transitions.items():
        offset = "no start predicted" if t["median_offset"] is None else f"median offset {t['median_offset']:+g}"
        lines.append(f"  {key:<{width}}  {round(t['found'] * t['count'])}/{t['count']} found, {offset}")
    starts = ", ".join(f"{k} {v}" for k, v in sorted(report["false_starts"].items(), key=lambda kv: -kv[1]))
    lines.append(f"false starts by the true skill they fall in: {starts or 'none'}")
    return lines


def metric_table(metrics: dict) -> str:
    """A plain-text table of ``metrics`` (nested dicts flattened to ``a.b``), with a note per metric;
    ``boundary_by_transition`` follows it as :func:`transition_lines`."""
    by_transition = metrics.get("boundary_by_transition")
    rows = _flatten({k: v for k, v in metrics.items() if k != "boundary_by_transition"})
    width = max(len(k) for k in rows) if rows else 0
    values = {k: _format(v) for k, v in rows.items()}
    vwidth = max(len(v) for v in values.values()) if values else 0
    lines = [f"{'metric':<{width}}  {'value':>{vwidth}}  meaning", "-" * (width + vwidth + 11)]
    for key, value in values.items():
        note = METRIC_NOTES.get(key) or METRIC_NOTES.get(key.split(".")[0], "")
        if key.startswith("boundary_f1_by_tolerance."):
            note = f"boundary F1 within +-{key.rsplit('.', 1)[1]} steps"
        lines.append(f"{key:<{width}}  {value:>{vwidth}}  {note}".rstrip())
    if by_transition:
        lines += transition_lines(by_transition)
    return "\n".join(lines)


def written_files(run_dir: str | Path, patterns: tuple[str, ...] = ("*.png", "metrics.json", "checkpoint.pt")) -> list[Path]:
    """The plots, metrics and checkpoint a run left in ``run_dir``, in a stable order."""
    run_dir = Path(run_dir)
    return [p for pattern in patterns for p in sorted(run_dir.glob(pattern))]
