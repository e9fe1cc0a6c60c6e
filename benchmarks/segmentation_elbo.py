"""Does one model's TVI bound prefer the true segmentation? (issue 3's question, issue 13's item 6)

For each π variant and each prior over an option's z, it trains **one** segment VAE (q's encoder
and π, :class:`~tvirl.objectives.SkillVAELoss`, β = 1) on random segments in the option-length
bounds — so that training favours no segmentation — and then scores that same model's held-out
bound per step (Σ log π − Σ KL, per valid step) under every segmentation:

* ``true``: the stored skill boundaries;
* ``late``: every true boundary ``--shift`` steps later (the lag TVI's boundaries showed);
* ``regular``: one option every ``min_length`` steps (what TVI collapsed to);
* ``random``: fresh random lengths in the bounds.

The priors: ``normal``, N(0, I) as in the paper's KL; ``learned``, p(z | s at the option's start,
the previous option's z), a Gaussian MLP trained by the KL — the role η plays as q's prior in TVI.
If the truth's margin over the best other segmentation shrinks or turns negative with the
learned prior, a predictable next option costs too little and the bound prefers more options.

Every cell is repeated over ``--seeds`` and, on the synthetic data, over ``--noise`` levels (the
generator's ``observation_noise``, in its joint units, one stored dataset per level). It prints
mean ± std over the seeds.

    python benchmarks/segmentation_elbo.py --variants paper phase_fixed --priors normal learned \\
        --seeds 0 1 2 --noise 0 0.01 --updates 400 --threads 1 -- \\
        data.params.num_trajectories=500 data.name=syn500

Trailing arguments are Hydra overrides of the tvi_offline recipe (data=…, model.*).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributions as D
from omegaconf import DictConfig
from torch import nn
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from reconstruction import compose_config  # noqa: E402
from tvi_utils import make_dataset  # noqa: E402

from tvirl.data import contract as C  # noqa: E402
from tvirl.data.sampler import TrajectoryBatcher  # noqa: E402
from tvirl.modules import TVIModelConfig, make_tvi_modules, model_config_from_hydra  # noqa: E402
from tvirl.objectives import SkillVAELoss  # noqa: E402

VARIANTS = {  # π as in the paper, and the DMP-like π: memoryless, option phase, learned or fixed scale
    "paper": {},
    "phase": {"low_level_prev_action": False, "low_level_memoryless": True, "low_level_phase": True},
    "phase_fixed": {"low_level_prev_action": False, "low_level_memoryless": True, "low_level_phase": True,
                    "low_level_scale": "sigma"},
}
PRIORS = ("normal", "learned")
SEGMENTATIONS = ("true", "late", "regular", "random")


class OptionPrior(nn.Module):
    """p(z | s_start, z_previous): a diagonal Gaussian from an MLP (η's z head at an option start)."""

    def __init__(self, state_dim: int, z_dim: int, hidden_size: int = 64, min_scale: float = 1e-3) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(state_dim + z_dim, hidden_size), nn.ELU(),
                                 nn.Linear(hidden_size, hidden_size), nn.ELU(), nn.Linear(hidden_size, 2 * z_dim))
        self.min_scale = min_scale

    def forward(self, observation: torch.Tensor, previous_z: torch.Tensor) -> D.Normal:
        loc, raw = self.net(torch.cat([observation, previous_z], -1)).chunk(2, -1)
        return D.Normal(loc, nn.functional.softplus(raw) + self.min_scale)


def regular_starts(mask: torch.Tensor, every: int) -> torch.Tensor:
    """One option every ``every`` steps ``[B, T]``."""
    return (torch.arange(mask.shape[1], device=mask.device) % every == 0).expand(*mask.shape).clone()


def shifted_starts(boundary: torch.Tensor, shift: int) -> torch.Tensor:
    """The true starts after the first ``shift`` steps later (a start pushed past the row's end is
    dropped); the first step stays the first start."""
    later = boundary.clone()
    later[:, 0] = False
    starts = torch.zeros_like(boundary)
    starts[:, shift:] = later[:, : boundary.shape[1] - shift]
    starts[:, 0] = True
    return starts


def add_segmentations(batch, every: int, shift: int):
    """Write each fixed segmentation under ``("segmentation", name)`` (``random`` is drawn by the loss)."""
    boundary = batch.get(C.SKILL_BOUNDARY).bool()
    batch.set(("segmentation", "true"), boundary)
    batch.set(("segmentation", "late"), shifted_starts(boundary, shift))
    batch.set(("segmentation", "regular"), regular_starts(batch.get(C.MASK), every))
    return batch


def scoring_loss(loss: SkillVAELoss, segmentation: str) -> SkillVAELoss:
    """The same q encoder, π and prior under another segmentation (no new parameters)."""
    if segmentation == "random":
        return SkillVAELoss(loss.variational, loss.low_level, kl_weight=1.0, prior=loss.prior)
    scorer = SkillVAELoss(loss.variational, loss.low_level, kl_weight=1.0, use_segmentation=True, prior=loss.prior)
    scorer.set_keys(segmentation=("segmentation", segmentation))
    return scorer


def make_loss(model: TVIModelConfig, prior: str, lr: float) -> tuple[SkillVAELoss, torch.optim.Optimizer]:
    """The shared model: trained on random segments, with an N(0, I) or a learned prior."""
    q, pi, _ = make_tvi_modules(model)
    learned = OptionPrior(model.state_dim, model.z_dim, model.hidden_size) if prior == "learned" else None
    loss = SkillVAELoss(q, pi, kl_weight=1.0, prior=learned)
    return loss, torch.optim.Adam(loss.parameters(), lr)


@torch.no_grad()
def bound_per_step(loss: SkillVAELoss, batches: list, segmentation: str, seed: int) -> float:
    """Held-out Σ log π − Σ KL per valid step under one segmentation (z drawn with a fixed seed)."""
    torch.manual_seed(seed)
    scorer, total, steps = scoring_loss(loss, segmentation), 0.0, 0
    for batch in batches:
        out = scorer(batch)
        n = int(batch.get(C.MASK).sum())
        total += (float(out["log_prob_low_level"]) - float(out["loss_kl"])) * n  # kl_weight 1: Σ KL / steps
        steps += n
    return total / steps


def train(loss: SkillVAELoss, optim: torch.optim.Optimizer, batcher: TrajectoryBatcher, updates: int, desc: str) -> None:
    done, bar = 0, tqdm(total=updates, desc=desc, leave=False, file=sys.stderr)
    while done < updates:
        for batch in batcher:
            out = loss(batch)
            optim.zero_grad()
            (out["loss_low_level"] + out["loss_kl"]).backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), 10.0)
            optim.step()
            done += 1
            bar.update()
            if done == updates:
                break
    bar.close()


def measure(cfg: DictConfig, args: argparse.Namespace, noise: float) -> list[tuple[str, str, float, list[dict]]]:
    """Every (variant, prior) cell at one noise level: per seed, the bound under each segmentation."""
    dataset = make_dataset(cfg)
    if not dataset.metadata["has_skills"]:
        raise SystemExit(f"dataset {dataset.dataset_id} has no ground-truth skills to compare against")
    base = model_config_from_hydra(cfg, dataset.metadata)
    every = base.option_lengths.min
    test = [add_segmentations(b, every, args.shift) for b in TrajectoryBatcher(dataset, "test", 64, cfg.data.max_length, seed=0)]
    actions = torch.cat([b.get(C.ACTION)[b.get(C.MASK)] for b in test])
    print(f"dataset {dataset.dataset_id} (observation noise {noise}): held-out action variance (mean over dims) "
          f"{float(actions.var(0).mean()):.5f}; sizes hidden {base.hidden_size} x {base.num_layers}, z {base.z_dim}; "
          f"{args.updates} updates on random segments in [{base.option_lengths.min}, {base.option_lengths.upper}]",
          flush=True)
    cells = []
    for variant in args.variants:
        options = {k: (args.sigma if v == "sigma" else v) for k, v in VARIANTS[variant].items()}
        for prior in args.priors:
            per_seed = []
            for seed in args.seeds:
                torch.manual_seed(seed)
                loss, optim = make_loss(dataclasses.replace(base, **options), prior, args.lr)
                batcher = TrajectoryBatcher(dataset, "train", args.batch_size, cfg.data.max_length, seed=seed)
                start = time.perf_counter()
                train(loss, optim, batcher, args.updates, f"{variant}/{prior}/noise {noise}/seed {seed}")
                scores = {name: bound_per_step(loss, test, name, seed) for name in args.segmentations}
                scores["minutes"] = (time.perf_counter() - start) / 60
                per_seed.append(scores)
            cells.append((variant, prior, noise, per_seed))
    return cells


def summary_rows(cells: list[tuple[str, str, float, list[dict]]], segmentations: list[str]) -> list[str]:
    """One Markdown row per cell: mean ± std of each segmentation's bound, and the truth's margin
    over the best other segmentation (per seed, then mean ± std)."""
    rows = []
    for variant, prior, noise, per_seed in cells:
        values = [f"{np.mean([s[n] for s in per_seed]):.2f} ± {np.std([s[n] for s in per_seed]):.2f}" for n in segmentations]
        others = [n for n in segmentations if n != "true"]
        margin = [s["true"] - max(s[n] for n in others) for s in per_seed] if "true" in segmentations and others else [np.nan]
        minutes = np.mean([s["minutes"] for s in per_seed])
        rows.append(f"| {variant} | {prior} | {noise:g} | {len(per_seed)} | " + " | ".join(values)
                    + f" | {np.mean(margin):+.2f} ± {np.std(margin):.2f} | {minutes:.2f} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=400)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--sigma", type=float, default=0.02, help="π's fixed action scale (phase_fixed)")
    parser.add_argument("--variants", nargs="+", default=["paper", "phase_fixed"], choices=list(VARIANTS))
    parser.add_argument("--priors", nargs="+", default=list(PRIORS), choices=PRIORS)
    parser.add_argument("--segmentations", nargs="+", default=list(SEGMENTATIONS), choices=SEGMENTATIONS)
    parser.add_argument("--shift", type=int, default=2, help="steps by which 'late' delays each true boundary")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0],
                        help="observation noise levels of the synthetic generator (one dataset per level)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the tvi_offline recipe (after --)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    defaults = ["preset=paper", "model.hidden_size=64", "model.num_layers=2", "model.z_dim=16"]  # REINFORCE modules
    cells = []
    for noise in args.noise:
        cfg = compose_config(defaults + args.overrides)
        if noise > 0:
            if cfg.data.source != "synthetic":
                raise SystemExit(f"--noise {noise}: observation noise is a parameter of the synthetic generator, "
                                 f"not of data source {cfg.data.source!r} (use --noise 0)")
            cfg = compose_config(defaults + args.overrides + [f"data.params.observation_noise={noise}",
                                                              f"data.name={cfg.data.name}-noise{noise:g}"])
        cells += measure(cfg, args, noise)
    print(f"\nheld-out bound per step of one model trained on random segments, scored under each segmentation "
          f"(mean ± std over seeds {args.seeds}; late = true + {args.shift} steps):\n")
    print("| π | prior | noise | seeds | " + " | ".join(args.segmentations) + " | true − best other | min/seed |")
    print("|---|---|---|---|" + "---|" * len(args.segmentations) + "---|---|")
    for row in summary_rows(cells, args.segmentations):
        print(row)


if __name__ == "__main__":
    main()
