"""Does the exact estimator find the best segmentation its own model class allows?

Trains the exact estimator's option model (q and π, no η) three ways on the same data and
scores each on the held-out split:

* ``exact``: maximise log Z (the recipe's objective at temperature 1 throughout);
* ``annealed``: maximise T·log Z_T with T annealed linearly from ``--temperature`` to 1 over the
  first ``--anneal-fraction`` of the updates (deterministic annealing, ``loss.temperature``);
* ``truth``: maximise the score of the stored (ground-truth) segmentation alone, a supervised
  reference that the unsupervised objectives can be compared with.

It prints, per mode and seed, the held-out log Z per step (the quantity both unsupervised
objectives maximise: if ``truth`` scores higher than ``exact``, the exact objective stopped in a
worse optimum of its own criterion, not at a model-class limit), the boundary F1 of the MAP
segmentation, its options per trajectory, and the held-out log-likelihood of the true
segmentation under each trained model.

    python benchmarks/local_optima.py --seeds 0 1 2 --updates 600 --threads 1 -- \\
        data=robosuite data.path=lift100.hdf5 data.name=lift100

Trailing arguments are Hydra overrides of the tvi_offline recipe (data=…, model.*).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from reconstruction import compose_config  # noqa: E402
from tvi_utils import make_dataset, train_batch_size  # noqa: E402

from tvirl.data import contract as C  # noqa: E402
from tvirl.data.sampler import TrajectoryBatcher  # noqa: E402
from tvirl.eval.segmentation import boundaries_from_flags, boundary_scores_many  # noqa: E402
from tvirl.modules import make_segmental_modules, model_config_from_hydra  # noqa: E402
from tvirl.modules.semi_markov import log_partition, viterbi  # noqa: E402

MODES = ("exact", "annealed", "truth")


def true_path_score(score: torch.Tensor, batch, min_length: int, max_length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Σ of the stored segmentation's option scores per trajectory ``[B]`` and which rows it fits
    (every true option within the length bounds) ``[B]`` bool."""
    mask = batch.get(C.MASK)
    starts = batch.get(C.SKILL_BOUNDARY).clone() & mask
    starts[:, 0] = True
    B, T = mask.shape
    rows = mask.sum(-1)
    t = torch.arange(T, device=mask.device).expand(B, T)
    # each start's option ends at the next start (or the row's end)
    nxt = torch.where(starts, t, torch.full_like(t, T)).flip(1).cummin(1).values.flip(1)
    following = torch.cat([nxt[:, 1:], torch.full_like(nxt[:, :1], T)], 1)
    end = torch.minimum(following, rows.unsqueeze(1))
    length = end - t
    fits = ((length >= min_length) & (length <= max_length)) | ~starts
    index = (length - min_length).clamp(0, score.shape[-1] - 1).unsqueeze(-1)
    picked = score.gather(2, index).squeeze(-1) * starts
    return picked.sum(-1), fits.all(-1)


def train(cfg, dataset, mode: str, args, seed: int):
    torch.manual_seed(seed)
    posterior, _ = make_segmental_modules(model_config_from_hydra(cfg, dataset.metadata))
    opt = torch.optim.Adam(posterior.parameters(), lr=cfg.optim.lr)
    batcher = TrajectoryBatcher(dataset, "train", train_batch_size(cfg, dataset), cfg.train.max_length, seed=seed)
    lo, hi = posterior.min_length, posterior.max_length
    done, bar = 0, tqdm(total=args.updates, desc=f"{mode} seed {seed}", leave=False)
    while done < args.updates:
        for batch in batcher:
            fraction = done / max(1.0, args.anneal_fraction * args.updates)
            temperature = 1.0 + (args.temperature - 1.0) * max(0.0, 1.0 - fraction) if mode == "annealed" else 1.0
            parts = posterior.segment_scores(batch, sample=True)
            n = batch.get(C.MASK).sum().clamp_min(1)
            if mode == "truth":
                value, fits = true_path_score(parts["score"], batch, lo, hi)
                loss = -(value * fits).sum() / (batch.get(C.MASK).sum(-1) * fits).sum().clamp_min(1)
            else:
                loss = -temperature * log_partition(parts["score"] / temperature, parts["rows"], lo).sum() / n
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(posterior.parameters(), cfg.optim.grad_clip)
            opt.step()
            done += 1
            bar.update()
            if done >= args.updates:
                break
    bar.close()
    return posterior


@torch.no_grad()
def evaluate(posterior, dataset) -> dict[str, float]:
    pred, true, ns = [], [], []
    log_z = truth = steps = truth_steps = 0.0
    for batch in TrajectoryBatcher(dataset, "test", 64, None, shuffle=False):
        parts = posterior.segment_scores(batch, sample=False)
        score, rows = parts["score"], parts["rows"]
        log_z += float(log_partition(score, rows, posterior.min_length).sum())
        steps += float(rows.sum())
        value, fits = true_path_score(score, batch, posterior.min_length, posterior.max_length)
        truth += float((value * fits).sum())
        truth_steps += float((rows * fits).sum())
        starts, _ = viterbi(score, rows, posterior.min_length)
        for r in range(batch.shape[0]):
            n = int(rows[r])
            pred.append(boundaries_from_flags(starts[r, :n].cpu().numpy()))
            true.append(boundaries_from_flags(batch.get(C.SKILL_BOUNDARY)[r, :n].cpu().numpy()))
            ns.append(n)
    return {
        "log_z": log_z / steps, "truth": truth / max(truth_steps, 1.0),
        "f1_2": boundary_scores_many(pred, true, 2, ns).f1, "f1_5": boundary_scores_many(pred, true, 5, ns).f1,
        "options": float(np.mean([len(p) + 1 for p in pred])), "true_options": float(np.mean([len(t) + 1 for t in true])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--updates", type=int, default=600)
    parser.add_argument("--temperature", type=float, default=10.0)
    parser.add_argument("--anneal-fraction", type=float, default=0.6)
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--plot", default=None, help="write a figure of the summary here (png)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the tvi_offline recipe (after --)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = compose_config(args.overrides)
    dataset = make_dataset(cfg)
    if not dataset.metadata["has_skills"]:
        raise SystemExit(f"dataset {dataset.dataset_id} stores no ground-truth skills: nothing to compare with")
    print("| mode | seed | held-out log Z / step | true segmentation's log-lik / step | F1 ±2 | F1 ±5 | "
          "options/traj (true) | train s |")
    print("|---|---|---|---|---|---|---|---|")
    results: dict[str, list[dict]] = {m: [] for m in args.modes}
    for seed in args.seeds:
        for mode in args.modes:
            started = time.time()
            scores = evaluate(train(cfg, dataset, mode, args, seed).eval(), dataset)
            results[mode].append(scores)
            print(f"| {mode} | {seed} | {scores['log_z']:.3f} | {scores['truth']:.3f} | {scores['f1_2']:.3f} | "
                  f"{scores['f1_5']:.3f} | {scores['options']:.2f} ({scores['true_options']:.2f}) | "
                  f"{time.time() - started:.0f} |", flush=True)
    print("\n| mode | seeds | held-out log Z / step | true segmentation's log-lik / step | F1 ±2 | F1 ±5 | options/traj |")
    print("|---|---|---|---|---|---|---|")
    for mode, rows in results.items():
        cells = [f"{np.mean([r[k] for r in rows]):.3f} ± {np.std([r[k] for r in rows]):.3f}"
                 for k in ("log_z", "truth", "f1_2", "f1_5", "options")]
        print(f"| {mode} | {len(rows)} | " + " | ".join(cells) + " |")
    if args.plot:
        plot_summary(results, args.plot, title=" ".join(args.overrides) or "default data")
        print(f"figure: {args.plot}")


def plot_summary(results: dict[str, list[dict]], path: str, title: str = "") -> None:
    """Bars (mean ± std over seeds) of the held-out log Z per step and the boundary F1 ±2 per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for ax, key, label in ((axes[0], "log_z", "held-out log Z / step"), (axes[1], "f1_2", "boundary F1 ±2")):
        values = [[r[key] for r in results[m]] for m in modes]
        ax.bar(modes, [np.mean(v) for v in values], yerr=[np.std(v) for v in values], capsize=4,
               color=["tab:gray", "tab:blue", "tab:green"][: len(modes)])
        for i, v in enumerate(values):
            ax.scatter([i] * len(v), v, color="k", s=10, zorder=3)
        ax.set_ylabel(label)
        if key == "log_z":
            low = min(min(v) for v in values)
            ax.set_ylim(low - 0.1 * abs(low) - 0.5, None)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
