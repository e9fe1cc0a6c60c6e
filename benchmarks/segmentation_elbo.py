"""How strongly does the TVI bound prefer the true segmentation? (issue 3's "find out why")

TVI can only recover the true skills if, for the π it trains, the bound
E_q[Σ log π(a_t | ·, z_t)] − KL(q ‖ prior) is higher under the true segmentation than under
the degenerate ones it collapses to. This script measures that directly: for each π variant it
trains q's encoder and π as a segment VAE (:class:`~tvirl.objectives.SkillVAELoss`, β = 1, a
standard-normal prior) under a *fixed* segmentation — the ground truth, one option every
``min_length`` steps ("regular", what TVI collapses to) or random lengths in the option-length
bounds — and prints held-out per-step log π, KL, the bound (log π − KL) and π's action MSE,
then the bound of each trained model *re-scored under every segmentation*: if the model trained
on the regular segmentation prefers it while the one trained on the truth prefers the truth,
the joint optimisation has two self-consistent optima and where it starts decides which one
it finds.

    python benchmarks/segmentation_elbo.py --updates 1500 --threads 1 \
        data.params.num_trajectories=500 data.name=syn500

Trailing arguments are Hydra overrides of the tvi_offline recipe (data=…, model.*).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig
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
SEGMENTATIONS = ("true", "regular", "random")
REGULAR_KEY = ("segmentation", "regular")


def regular_starts(batch, every: int) -> torch.Tensor:
    T = batch.shape[1]
    return (torch.arange(T, device=batch.device) % every == 0).expand(*batch.shape).clone()


def make_loss(model: TVIModelConfig, segmentation: str, lr: float) -> tuple[SkillVAELoss, torch.optim.Optimizer]:
    q, pi, _ = make_tvi_modules(model)
    if segmentation == "random":
        loss = SkillVAELoss(q, pi, kl_weight=1.0)
    else:
        loss = SkillVAELoss(q, pi, kl_weight=1.0, use_segmentation=True)
        if segmentation == "regular":
            loss.set_keys(segmentation=REGULAR_KEY)
    return loss, torch.optim.Adam(loss.parameters(), lr)


def prepare(batch, segmentation: str, every: int):
    if segmentation == "regular":
        batch.set(REGULAR_KEY, regular_starts(batch, every))
    return batch


@torch.no_grad()
def evaluate(loss: SkillVAELoss, batcher: TrajectoryBatcher, segmentation: str, every: int) -> dict:
    totals, steps = {"log_prob_low_level": 0.0, "kl": 0.0, "action_mse": 0.0}, 0
    for batch in batcher:
        out = loss(prepare(batch, segmentation, every))
        n = int(batch.get(C.MASK).sum())
        totals["log_prob_low_level"] += float(out["log_prob_low_level"]) * n
        totals["kl"] += float(out["loss_kl"]) * n  # kl_weight 1: loss_kl = Σ KL / steps
        totals["action_mse"] += float(out["action_mse"]) * n
        steps += n
    result = {key: value / steps for key, value in totals.items()}
    result["bound"] = result["log_prob_low_level"] - result["kl"]
    return result


def run(cfg: DictConfig, args: argparse.Namespace) -> None:
    dataset = make_dataset(cfg)
    if not dataset.metadata["has_skills"]:
        raise SystemExit(f"dataset {dataset.dataset_id} has no ground-truth skills to compare against")
    base = model_config_from_hydra(cfg, dataset.metadata)
    every = base.option_lengths.min
    train = TrajectoryBatcher(dataset, "train", args.batch_size, cfg.data.max_length, seed=args.seed)
    test = TrajectoryBatcher(dataset, "test", 64, cfg.data.max_length, seed=args.seed)
    actions = torch.cat([b.get(C.ACTION)[b.get(C.MASK)] for b in test])
    print(f"dataset {dataset.dataset_id}: sizes hidden {base.hidden_size} x {base.num_layers}, z {base.z_dim}; "
          f"{args.updates} updates, lr {args.lr}, batch {args.batch_size}; regular = every {every} steps; "
          f"σ (phase_fixed) = {args.sigma}; held-out action variance (mean over dims) "
          f"{float(actions.var(0).mean()):.5f}")
    cross = []
    print("| π | segmentation | log π / step | KL / step | bound / step | action MSE | minutes |")
    print("|---|---|---|---|---|---|---|")
    for variant in args.variants:
        options = {k: (args.sigma if v == "sigma" else v) for k, v in VARIANTS[variant].items()}
        for segmentation in args.segmentations:
            torch.manual_seed(args.seed)
            loss, optim = make_loss(dataclasses.replace(base, **options), segmentation, args.lr)
            start, done = time.perf_counter(), 0
            bar = tqdm(total=args.updates, desc=f"{variant} on {segmentation}", leave=False, file=sys.stderr)
            while done < args.updates:
                for batch in train:
                    out = loss(prepare(batch, segmentation, every))
                    optim.zero_grad()
                    (out["loss_low_level"] + out["loss_kl"]).backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), 10.0)
                    optim.step()
                    done += 1
                    bar.update()
                    if done == args.updates:
                        break
            bar.close()
            r = evaluate(loss, test, segmentation, every)
            minutes = (time.perf_counter() - start) / 60
            print(f"| {variant} | {segmentation} | {r['log_prob_low_level']:.2f} | {r['kl']:.2f} | "
                  f"{r['bound']:.2f} | {r['action_mse']:.5f} | {minutes:.1f} |", flush=True)
            rescored = [evaluate(rescore(loss, other), test, other, every)["bound"] for other in args.segmentations]
            cross.append((variant, segmentation, rescored))
    print("\nbound / step of each trained model (rows) re-scored under each segmentation (columns):\n")
    print("| π | trained on | " + " | ".join(f"scored on {name}" for name in args.segmentations) + " |")
    print("|---|---|" + "---|" * len(args.segmentations))
    for variant, segmentation, rescored in cross:
        print(f"| {variant} | {segmentation} | " + " | ".join(f"{value:.2f}" for value in rescored) + " |")


def rescore(loss: SkillVAELoss, segmentation: str) -> SkillVAELoss:
    """The same q encoder and π under another fixed segmentation (no new parameters)."""
    if segmentation == "random":
        return SkillVAELoss(loss.variational, loss.low_level, kl_weight=1.0)
    other = SkillVAELoss(loss.variational, loss.low_level, kl_weight=1.0, use_segmentation=True)
    if segmentation == "regular":
        other.set_keys(segmentation=REGULAR_KEY)
    return other


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--sigma", type=float, default=0.02, help="π's fixed action scale (phase_fixed)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--segmentations", nargs="+", default=list(SEGMENTATIONS), choices=SEGMENTATIONS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    argv = sys.argv[1:]
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]  # Hydra overrides, wherever they stand
    args, unknown = parser.parse_known_args([a for a in argv if a not in overrides])
    overrides += unknown
    if args.threads:
        torch.set_num_threads(args.threads)
    defaults = ["preset=paper", "model.hidden_size=64", "model.num_layers=2", "model.z_dim=16"]  # REINFORCE modules
    run(compose_config(defaults + overrides), args)


if __name__ == "__main__":
    main()
