"""Held-out reconstruction and segmentation of TVI against the baselines (the paper's Table 1).

    OMP_NUM_THREADS=1 python benchmarks/reconstruction.py --out outputs/recon_synthetic \
        --seeds 0 1 2 --budget 3 model.hidden_size=64 model.num_layers=2 model.z_dim=16
    python benchmarks/reconstruction.py --out outputs/recon_roboturk --budget 2 \
        data=roboturk data.path=/path/to/demo.hdf5

Trailing ``key=value`` arguments are Hydra overrides of the ``tvi_offline`` recipe's config
(``recipes/conf``): ``data=`` picks the dataset, ``model.*`` the network sizes (TVI and the
flat VAE share them), ``optim.lr``, ``train.batch_size`` etc. Every method is fitted on the
dataset's training split and scored on its held-out split — the same trajectories, all state
dims, normalised units (the stored data's): MSE over all T states of each trajectory (the first
is the given start state for every method), mean over trajectories. Where the data have
ground-truth skills, segmenting methods also get boundary precision/recall/F1 (tolerance
``--tolerance`` steps, micro-averaged) and NMI/ARI of KMeans clusters of their segment codes
(k = number of skills); "code size" is how many numbers a method encodes of a trajectory
beyond its start state (DMP weights/goals/velocities, options' z and boundaries). Methods: TVI (recipe trainer, ``--budget`` minutes split between π's
pretraining and joint training), the flat VAE (as many epochs as TVI's pretrain + joint epochs,
whole trajectories, within ``--budget`` minutes; same sizes, lr, batch size), flat DMP with the
least-squares (``ls``) and rollout fits, H-DMP with the paper's acceleration criterion and the
``combined`` one, and two reference rows that encode nothing beyond the start state:
``hold_start`` (no motion) and ``mean_motion`` (the start state plus the training split's mean
displacement at each step). Seeds change the learned methods' initialisation and batch order and the
KMeans seed; the split is the dataset's own. Writes ``results.json``, ``results.md`` and one
``recon_<method>.png`` per method (first seed) into ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from tvi_utils import make_dataset, make_device, make_trainer

from tvirl.baselines import (DMP, FlatDMP, HierarchicalDMP, Reconstruction, ReconstructionBaseline,
                             reconstruct_all, score_methods)
from tvirl.baselines.flat_vae import FlatVAE
from tvirl.baselines.tvi_adapter import TVIReconstruction
from tvirl.data import contract as C
from tvirl.data.storage import DemonstrationDataset
from tvirl.eval.plots import plot_reconstructions
from tvirl.eval.segmentation import boundaries_from_flags, boundary_scores_many, cluster_scores, cluster_segments
from tvirl.modules import model_config_from_hydra

METHODS = ("tvi", "flat_vae", "flat_dmp[ls]", "flat_dmp[rollout]", "hdmp[acceleration]", "hdmp[combined]",
           "hold_start", "mean_motion")


class HoldStart(ReconstructionBaseline):
    """Reference row: every state is the start state (encodes nothing; what "no motion" scores)."""

    name = "hold_start"

    def reconstruct(self, trajectory: np.ndarray) -> Reconstruction:
        traj = self._check_fitted(trajectory)
        return Reconstruction(np.repeat(traj[:1], len(traj), 0))

    def code_size(self, trajectory: np.ndarray) -> int:
        return 0


class MeanMotion(ReconstructionBaseline):
    """Reference row: the start state plus the training split's mean displacement from the
    start at each step (a trajectory's last displacement carried past its end). It encodes
    nothing of the trajectory, so a learned method below it uses what it encodes."""

    name = "mean_motion"

    def fit(self, train_trajectories) -> "MeanMotion":
        super().fit(train_trajectories)
        trajs = [np.asarray(t, dtype=np.float64) for t in train_trajectories]
        width = max(len(t) for t in trajs)
        disp = [np.concatenate([t - t[:1], np.repeat(t[-1:] - t[:1], width - len(t), 0)]) for t in trajs]
        self.mean_displacement_ = np.mean(disp, axis=0)
        return self

    def reconstruct(self, trajectory: np.ndarray) -> Reconstruction:
        traj = self._check_fitted(trajectory)
        disp = self.mean_displacement_
        if len(traj) > len(disp):
            disp = np.concatenate([disp, np.repeat(disp[-1:], len(traj) - len(disp), 0)])
        return Reconstruction(traj[:1] + disp[: len(traj)])

    def code_size(self, trajectory: np.ndarray) -> int:
        return 0
METRICS = ("mse", "train_mse", "boundary_precision", "boundary_recall", "boundary_f1", "nmi", "ari")


def compose_config(overrides: list[str]) -> DictConfig:
    """The tvi_offline recipe's config with Hydra overrides (``data=roboturk``, ``model.*``…)."""
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        return compose("tvi_offline", overrides=["run_dir=unused", *overrides])


def split_states(dataset: DemonstrationDataset, split: str) -> tuple[list[int], list[np.ndarray], list | None]:
    """Trajectory ids, [T, D] states and (where stored) per-state skill ids of one split."""
    starts, lengths = dataset.episode_bounds
    data, ids = dataset.data, dataset.split_ids(split)
    states, skills = [], [] if dataset.metadata["has_skills"] else None
    for i in ids:
        rows = slice(int(starts[i]), int(starts[i] + lengths[i]))
        obs, last = data[C.OBSERVATION][rows], data[(C.NEXT, C.OBSERVATION)][rows][-1:]
        states.append(torch.cat([obs, last]).double().numpy())
        if skills is not None:
            sid = data[C.SKILL_ID][rows].numpy()
            skills.append(np.concatenate([sid, sid[-1:]]))
    return ids, states, skills


def train_tvi(cfg: DictConfig, dataset: DemonstrationDataset, run_dir: Path, minutes: float,
              device: torch.device, pretrain_fraction: float) -> TVIReconstruction:
    """TVI through the recipe's trainer: π's pretraining for a share of the budget, then joint."""
    trainer, (q, pi, _) = make_trainer(cfg, dataset, run_dir, device)
    trainer.progress = False
    start = time.monotonic()
    joint_epochs = trainer.joint_epochs
    trainer.joint_epochs, trainer.max_minutes = 0, minutes * pretrain_fraction
    trainer.fit()
    trainer.pretrain_epochs, trainer.joint_epochs = trainer.epoch, joint_epochs
    trainer.max_minutes = max(minutes - (time.monotonic() - start) / 60, 1e-3)
    trainer.fit()
    print(f"  tvi: {trainer.pretrain_epochs} pretrain + {trainer.epoch - trainer.pretrain_epochs} joint epochs, "
          f"{trainer.update} updates, {(time.monotonic() - start) / 60:.1f} min", flush=True)
    return TVIReconstruction(q, pi, device=device)


def make_methods(cfg: DictConfig, dataset: DemonstrationDataset, train: list[np.ndarray], seed: int,
                 budget: float, run_dir: Path, device: torch.device, names=METHODS,
                 pretrain_fraction: float = 0.3) -> dict:
    """Every method fitted on the training split (learned ones with this seed and budget)."""
    methods = {}
    for name in names:
        t0 = time.monotonic()
        torch.manual_seed(seed)
        if name == "tvi":
            run_cfg = cfg.copy()
            run_cfg.seed = seed
            method = train_tvi(run_cfg, dataset, run_dir / f"tvi_seed{seed}", budget, device, pretrain_fraction)
            method.fit(train)
        elif name == "flat_vae":
            model = model_config_from_hydra(cfg, dataset.metadata)
            method = FlatVAE(hidden=model.hidden_size, layers=model.num_layers, z_dim=model.z_dim,
                             kl_weight=cfg.loss.pretrain_kl_weight, lr=cfg.optim.lr, grad_clip=cfg.optim.grad_clip,
                             batch_size=cfg.train.batch_size, epochs=cfg.train.pretrain_epochs + cfg.train.joint_epochs,
                             max_minutes=budget, seed=seed, min_scale=model.min_scale,
                             device=device).fit_dataset(dataset)
            print(f"  flat_vae: {method.epochs_done_} epochs, {len(method.history_)} updates", flush=True)
        elif name.startswith("flat_dmp["):
            method = FlatDMP(DMP(regression=name[len("flat_dmp["):-1])).fit(train)
        elif name.startswith("hdmp["):
            method = HierarchicalDMP(criterion=name[len("hdmp["):-1]).fit(train)
        elif name in ("hold_start", "mean_motion"):
            method = (HoldStart() if name == "hold_start" else MeanMotion()).fit(train)
        else:
            raise ValueError(f"unknown method {name!r}; expected some of {METHODS}")
        methods[name] = method
        print(f"  fitted {name} in {time.monotonic() - t0:.1f} s", flush=True)
    return methods


def score_seed(methods: dict, test: list[np.ndarray], skills: list | None, seed: int, tolerance: int) -> tuple[dict, dict]:
    """Per-method metrics on the held-out trajectories, and the reconstructions."""
    recs = reconstruct_all(methods, test)
    mse = score_methods(methods, test, recs)
    lengths = [len(t) for t in test]
    out = {}
    for name in methods:
        m = {"mse": float(mse[name].mean()), "mse_per_trajectory": mse[name].tolist()}
        bounds = [r.boundaries for r in recs[name]]
        if skills is not None and bounds[0] is not None:
            truth = [boundaries_from_flags(np.concatenate([[False], s[1:] != s[:-1]])) for s in skills]
            b = boundary_scores_many(bounds, truth, tolerance, lengths)
            m.update(boundary_precision=b.precision, boundary_recall=b.recall, boundary_f1=b.f1)
            codes = [r.segment_codes for r in recs[name]]
            k = min(len(np.unique(np.concatenate(skills))), sum(len(c) for c in codes))
            c = cluster_scores(cluster_segments(bounds, codes, lengths, k, seed), skills)
            m.update(nmi=c.nmi, ari=c.ari)
        if bounds[0] is not None:
            m["segments_per_trajectory"] = float(np.mean([len(b) + 1 for b in bounds]))
        m["code_size"] = float(np.mean([code_size(methods[name], t, r) for t, r in zip(test, recs[name])]))
        out[name] = m
    return out, recs


def code_size(method, trajectory: np.ndarray, rec) -> int:
    """Numbers the method encodes of a trajectory beyond its start state (DMPs: their own
    count; learned methods: z per option plus the option boundaries)."""
    if hasattr(method, "code_size"):
        return int(method.code_size(trajectory))
    if rec.segment_codes is None:
        return int(method.z_dim if hasattr(method, "z_dim") else method.variational.z_dim)
    return int(rec.segment_codes.size + len(rec.boundaries))


def plot_method(name: str, recs, test, skills, path: Path, num: int = 3) -> None:
    truth = None
    if skills is not None:
        truth = [boundaries_from_flags(np.concatenate([[False], s[1:] != s[:-1]])) for s in skills[:num]]
    bounds = [r.boundaries if r.boundaries is not None else np.zeros(0, int) for r in recs[:num]]
    plot_reconstructions(test[:num], [r.states for r in recs[:num]], bounds, truth, path)


def run_benchmark(cfg: DictConfig, seeds: list[int], budget: float, out_dir: str | Path, *, names=METHODS,
                  tolerance: int = 2, max_test: int | None = None, pretrain_fraction: float = 0.3,
                  score_train: int = 0) -> dict:
    """Fit and score every method over ``seeds``; writes results.json/.md and plots into ``out_dir``.

    ``score_train`` > 0 also scores the first that many training trajectories (``train_mse``:
    how well a method fits data it was trained on, which the authors' evaluation reported).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = make_device(cfg.device)
    dataset = make_dataset(cfg)
    train_ids, train, _ = split_states(dataset, "train")
    test_ids, test, skills = split_states(dataset, "test")
    if not test:
        raise ValueError(f"dataset {dataset.dataset_id} has no held-out trajectories; raise data.split.test_fraction")
    if max_test is not None:
        test_ids, test = test_ids[:max_test], test[:max_test]
        skills = None if skills is None else skills[:max_test]
    print(f"data: {dataset.dataset_id}: {len(train)} train / {len(test)} held-out trajectories, "
          f"{test[0].shape[1]} dims, held-out lengths {min(map(len, test))}-{max(map(len, test))} states", flush=True)
    model = model_config_from_hydra(cfg, dataset.metadata)
    per_seed: dict[str, list[dict]] = {n: [] for n in names}
    for seed in seeds:
        print(f"seed {seed}", flush=True)
        methods = make_methods(cfg, dataset, train, seed, budget, out_dir / "runs", device, names, pretrain_fraction)
        scores, recs = score_seed(methods, test, skills, seed, tolerance)
        if score_train:
            for name, mse in score_methods(methods, train[:score_train]).items():
                scores[name]["train_mse"] = float(mse.mean())
        for name in names:
            per_seed[name].append({"seed": seed, "test_ids": list(test_ids), **scores[name]})
            if seed == seeds[0]:
                plot_method(name, recs[name], test, skills, out_dir / f"recon_{name.replace('[', '_').replace(']', '')}.png")
    summary = {}
    for name, runs in per_seed.items():
        summary[name] = {}
        for key in METRICS + ("segments_per_trajectory", "code_size"):
            values = [r[key] for r in runs if key in r]
            if values:
                summary[name][key] = {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}
    results = {
        "dataset": dataset.dataset_id, "request": dataset.metadata["request"], "train_ids": train_ids,
        "test_ids": test_ids, "seeds": list(seeds), "budget_minutes": budget, "tolerance": tolerance,
        "sizes": {"hidden": model.hidden_size, "layers": model.num_layers, "z_dim": model.z_dim},
        "config": OmegaConf.to_container(cfg, resolve=False), "summary": summary, "per_seed": per_seed,
    }
    with open(out_dir / "results.json", "w") as f:
        json.dump(results, f, indent=1)
    (out_dir / "results.md").write_text(markdown_table(results))
    return results


def markdown_table(results: dict) -> str:
    """Mean ± std over seeds of each metric, one row per method ("—": not applicable)."""
    def cell(stat: dict | None, key: str) -> str:
        if stat is None or not math.isfinite(stat["mean"]):
            return "—"
        if key == "code_size":
            return f"{stat['mean']:.0f}"
        return f"{stat['mean']:.3g} ± {stat['std']:.2g}" if key.endswith("mse") else f"{stat['mean']:.2f} ± {stat['std']:.2f}"

    head = ["method", "MSE", "train MSE", "P", "R", "F1", "NMI", "ARI", "segments", "code size"]
    caption = (f"dataset `{results['dataset']}`: {len(results['train_ids'])} train / {len(results['test_ids'])} "
               f"held-out trajectories; seeds {results['seeds']}; budget {results['budget_minutes']} min per learned "
               f"run; sizes {results['sizes']}; boundary tolerance ±{results['tolerance']}")
    lines = [caption, "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, stats in results["summary"].items():
        keys = list(METRICS) + ["segments_per_trajectory", "code_size"]
        lines.append("| " + " | ".join([name] + [cell(stats.get(k), k) for k in keys]) + " |")
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """The benchmark's flags and the Hydra overrides. ``key=value`` words are overrides wherever
    they stand, so one right after a list flag (``--methods a b data=mocap``) is not taken for
    a list item."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for results.json/.md and plots")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--budget", type=float, default=5.0, help="minutes per TVI / flat-VAE training run")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--tolerance", type=int, default=2, help="boundary match tolerance (steps)")
    parser.add_argument("--max-test", type=int, default=None, help="score only the first N held-out trajectories")
    parser.add_argument("--pretrain-fraction", type=float, default=0.3, help="share of TVI's budget for π pretraining")
    parser.add_argument("--score-train", type=int, default=0, help="also score the first N training trajectories")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    args, unknown = parser.parse_known_args([a for a in argv if a not in overrides])
    return args, overrides + unknown


def main() -> None:
    args, overrides = parse_args(sys.argv[1:])
    if args.threads:
        torch.set_num_threads(args.threads)
    if len(args.seeds) < 3:
        print(f"note: {len(args.seeds)} seed(s); the tables in docs/results.md use at least 3", file=sys.stderr)
    cfg = compose_config(overrides)
    results = run_benchmark(cfg, args.seeds, args.budget, args.out, names=args.methods, tolerance=args.tolerance,
                            max_test=args.max_test, pretrain_fraction=args.pretrain_fraction,
                            score_train=args.score_train)
    print(markdown_table(results))
    print(f"results in {args.out}")


if __name__ == "__main__":
    main()
