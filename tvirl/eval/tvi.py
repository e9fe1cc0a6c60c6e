"""Held-out evaluation of a trained TVI model: reconstruction, segmentation, embedding, plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from tvirl.data import contract as C
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import DemonstrationDataset
from tvirl.data.transforms import actions_are_state_differences
from tvirl.eval.plots import plot_boundary_posterior, plot_option_embedding, plot_reconstructions, plot_skill_clusters
from tvirl.eval.reconstruction import infer_options, reconstruct_states, reconstruction_errors
from tvirl.eval.segmentation import (
    boundaries_by_transition,
    boundaries_from_flags,
    boundary_offsets,
    boundary_scores_many,
    cluster_scores,
    cluster_segments,
    labels_from_boundaries,
)
from tvirl.modules import (
    HighLevelPolicy,
    LowLevelPolicy,
    SegmentalPosterior,
    OptionDecoder,
    VariationalNetwork,
    high_level_rollout,
)
from tvirl.modules.semi_markov import log_partition


def evaluate(
    variational: VariationalNetwork | SegmentalPosterior,
    low_level: LowLevelPolicy | OptionDecoder,
    dataset: DemonstrationDataset,
    out_dir: str | Path,
    *,
    split: str = "test",
    batch_size: int = 64,
    max_trajectories: int | None = None,
    tolerance: int = 2,
    num_plot: int = 4,
    max_embedding_points: int = 2000,
    device: torch.device | str = "cpu",
    seed: int = 0,
    high_level: HighLevelPolicy | None = None,
) -> dict:
    """Score q and π on ``split`` and write ``metrics.json`` and PNG plots into ``out_dir``.

    With ``high_level`` (η) and a segment decoder π, also score η's own rollouts
    (``high_level_*``): η chooses every option from s_1 and its own history, open loop. With the
    exact estimator, ``log_z_per_step`` is log Z over the split's steps: the log-likelihood of the
    held-out demonstrations, every segmentation and type summed out (exact with primitives; with
    the amortised encoder each option's ELBO at q's mean code).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    variational.eval(), low_level.eval()
    batcher = TrajectoryBatcher(dataset, split, batch_size, max_length=None, shuffle=False, device=device)
    integrate = actions_are_state_differences(dataset.metadata["preprocessing"])  # the open-loop rollout needs it
    has_skills = dataset.metadata["has_skills"]
    errors, lengths, pred_bounds, true_bounds, codes, true_ids, plots = [], [], [], [], [], [], []
    types: list[np.ndarray] = []  # per option, where π has primitive types (the code's discrete part)
    rollout_high_level = high_level is not None and integrate and not isinstance(low_level, LowLevelPolicy)
    eta_errors, eta_bounds, posterior_plots = [], [], []
    log_z, seen = 0.0, 0
    for batch in batcher:
        if max_trajectories is not None and seen >= max_trajectories:
            break
        batch = batch[: max_trajectories - seen] if max_trajectories is not None else batch
        seen += batch.shape[0]
        options = infer_options(variational, batch)
        if isinstance(variational, SegmentalPosterior):
            with torch.no_grad():
                parts = variational.segment_scores(batch, sample=False)
                log_z += float(log_partition(parts["score"], parts["rows"], variational.min_length).sum())
        b, z = options.get(variational.option_b_key), options.get(variational.option_z_key)
        if integrate:
            predicted = reconstruct_states(low_level, batch.get(C.OBSERVATION)[:, 0], z, b)
            errors.append(reconstruction_errors(predicted, batch).cpu())
        mask = batch.get(C.MASK)
        if rollout_high_level:
            high_level.eval()
            eta_states, eta_starts = high_level_rollout(high_level, low_level, batch)
            eta_errors.append(reconstruction_errors(eta_states, batch).cpu())
            eta_bounds += [boundaries_from_flags(eta_starts[r, : int(mask[r].sum())].cpu().numpy())
                           for r in range(batch.shape[0])]
        for row in range(batch.shape[0]):
            n = int(mask[row].sum())
            flags = b[row, :n].cpu().numpy()
            lengths.append(n)
            pred_bounds.append(boundaries_from_flags(flags))
            codes.append(z[row, :n][torch.as_tensor(flags, device=z.device)].cpu().numpy())
            if ("option", "type") in options.keys(True):
                types.append(options.get(("option", "type"))[row, :n][torch.as_tensor(flags, device=z.device)].cpu().numpy())
            if has_skills:
                true_bounds.append(boundaries_from_flags(batch.get(C.SKILL_BOUNDARY)[row, :n].cpu().numpy()))
                true_ids.append(batch.get(C.SKILL_ID)[row, :n].cpu().numpy())
            if ("option", "b_prob") in options.keys(True) and len(posterior_plots) < num_plot:
                posterior_plots.append((options.get(("option", "b_prob"))[row, :n].cpu().numpy(), pred_bounds[-1],
                                        true_bounds[-1] if has_skills else None))
            if integrate and len(plots) < num_plot:
                states = torch.cat([batch.get(C.OBSERVATION)[row, :n], batch.get((C.NEXT, C.OBSERVATION))[row, n - 1 : n]])
                plots.append((states.cpu().numpy(), predicted[row, : n + 1].cpu().numpy(), pred_bounds[-1],
                              true_bounds[-1] if has_skills else None))
    metrics: dict = {
        "split": split,
        "num_trajectories": len(lengths),
        "mean_option_length": float(np.sum(lengths) / sum(len(c) for c in codes)),
        "options_per_trajectory": float(np.mean([len(c) for c in codes])),
    }
    if isinstance(variational, SegmentalPosterior):
        metrics["log_z_per_step"] = log_z / float(np.sum(lengths))
    if integrate:
        per_trajectory = torch.cat(errors).numpy()
        metrics["reconstruction_mse"] = float(per_trajectory.mean())
        metrics["reconstruction_mse_median"] = float(np.median(per_trajectory))
    if rollout_high_level:
        metrics["high_level_reconstruction_mse"] = float(torch.cat(eta_errors).mean())
        metrics["high_level_options_per_trajectory"] = float(np.mean([len(b) + 1 for b in eta_bounds]))
        if has_skills:
            for tol in (2, 5):
                metrics[f"high_level_boundary_f1_{tol}"] = boundary_scores_many(eta_bounds, true_bounds, tol, lengths).f1
    skill_names = dataset.metadata["source_info"].get("skills")
    option_labels = None
    if has_skills:
        scores = boundary_scores_many(pred_bounds, true_bounds, tolerance, lengths)
        metrics.update({f"boundary_{k}": v for k, v in scores.as_dict().items()})
        metrics["boundary_tolerance"] = tolerance
        metrics["boundary_f1_by_tolerance"] = {
            str(tol): boundary_scores_many(pred_bounds, true_bounds, tol, lengths).f1 for tol in (1, 2, 3, 5, 8)
        }
        metrics["boundary_by_transition"] = boundaries_by_transition(pred_bounds, true_bounds, true_ids, tolerance,
                                                                     skill_names)
        offsets = boundary_offsets(pred_bounds, true_bounds)
        if offsets.size:
            metrics["boundary_offset_quartiles"] = [float(q) for q in np.percentile(offsets, [25, 50, 75])]
        num_skills = int(len(np.unique(np.concatenate(true_ids))))
        if types:  # scored on the type itself (as many clusters as π has types)
            clusters = [labels_from_boundaries(b, n, t) for b, n, t in zip(pred_bounds, lengths, types)]
            metrics["clustered_on"] = "primitive type"
        else:  # k-means on the continuous codes, as many clusters as true skills
            clusters = cluster_segments(pred_bounds, codes, lengths, min(num_skills, sum(len(c) for c in codes)), seed)
            metrics["clustered_on"] = f"k-means({num_skills}) of the codes"
        metrics.update(cluster_scores(clusters, true_ids).as_dict())
        plot_skill_clusters(np.concatenate(true_ids), np.concatenate(clusters), out_dir / "skill_clusters.png",
                            skill_names, f"held-out steps per true skill and {metrics['clustered_on']} "
                            f"(NMI {metrics['nmi']:.3f}, ARI {metrics['ari']:.3f})")
        starts = [np.concatenate([[0], p]).astype(int) for p in pred_bounds]
        option_labels = np.concatenate([ids[s] for ids, s in zip(true_ids, starts)])
    plot_option_embedding(np.concatenate(codes), option_labels, out_dir / "option_embedding.png",
                          skill_names, max_embedding_points, seed)
    if plots:
        states, predicted, pred_b, true_b = zip(*plots)
        plot_reconstructions(states, predicted, pred_b, true_b if has_skills else None,
                             out_dir / "reconstructions.png")
    if posterior_plots:
        probs, pred_b, true_b = zip(*posterior_plots)
        plot_boundary_posterior(probs, pred_b, true_b if has_skills else None, out_dir / "boundary_posterior.png")
    with open(out_dir / "metrics.json", "w") as f:
        json.dump(metrics, f, indent=1, sort_keys=True)
    return metrics
