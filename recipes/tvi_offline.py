"""Learn skills offline with TVI: pretrain π as a segment VAE, train q, π, η jointly, evaluate.

    python recipes/tvi_offline.py                          # synthetic benchmark, paper sizes
    python recipes/tvi_offline.py train=smoke              # the whole pipeline in a minute
    python recipes/tvi_offline.py data=roboturk data.path=/data/demo.hdf5
    python recipes/tvi_offline.py run_dir=outputs/x resume=true   # continue an interrupted run
    python recipes/tvi_offline.py checkpoint=outputs/x     # evaluate a saved run on its own data
    torchrun --nproc_per_node=2 recipes/tvi_offline.py run_dir=outputs/x   # data-parallel (docs/distributed.md)

Results (held-out split): ``<run_dir>/metrics.json`` and PNG plots; the checkpoint is
``<run_dir>/checkpoint.pt``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

# Spinning OpenMP workers slow LSTM updates several-fold on a shared CPU; set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tvi_utils import join_world, make_dataset, make_device, make_trainer  # noqa: E402

from tvirl.checkpoint import load_tvi  # noqa: E402
from tvirl.data.summary import brief_summary  # noqa: E402
from tvirl.eval.report import metric_table, written_files  # noqa: E402
from tvirl.eval.tvi import evaluate  # noqa: E402
from tvirl.trainers import NonFiniteLossError, RankFailureError  # noqa: E402


@hydra.main(config_path="conf", config_name="tvi_offline", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    world, device, run_dir = join_world(cfg, make_device(cfg.device))  # torchrun: this rank's part
    if world is not None and cfg.checkpoint:
        sys.exit("checkpoint=... evaluates in one process: run it without torchrun")
    if cfg.checkpoint:  # evaluate on the dataset the checkpoint was trained on (same request)
        tvi = load_tvi(cfg.checkpoint, map_location=device)
        q, pi, eta = tvi.q.to(device), tvi.pi.to(device), tvi.eta.to(device)
        dataset = tvi.dataset.open(root=cfg.data.root)
    else:
        dataset = make_dataset(cfg, world)
    root = f" --root {dataset.root}" if cfg.data.root else ""
    files, doing = (("metrics.json, plots", "evaluating on") if cfg.checkpoint
                    else ("checkpoint.pt, metrics.json, plots, logs/", "training on"))
    rank = "" if world is None else f"; rank {world.rank} of {world.size}"
    print(f"run directory: {run_dir.resolve()} ({files}); device: {device}{rank}\n{doing}:\n{brief_summary(dataset)}\n"
          f"(per-dimension statistics: tvirl-data{root} summary {dataset.dataset_id}; one trajectory as a plot: "
          f"tvirl-data{root} plot {dataset.dataset_id} --episode 0 --out trajectory.png)")
    if not dataset.split_ids("test"):
        sys.exit(f"dataset {dataset.dataset_id} has no held-out trajectories to evaluate on "
                 f"({dataset.metadata['num_trajectories']} in all); raise data.split.test_fraction or add "
                 "trajectories (motion capture: cut long trials with data.params.clip_frames=N)")
    if not cfg.checkpoint:
        trainer, (q, pi, eta) = make_trainer(cfg, dataset, run_dir, device, world)
        if cfg.resume:
            if not trainer.resume():
                sys.exit(f"resume=true but {trainer.checkpoint_path} does not exist")
            print(f"resumed from {trainer.checkpoint_path} at epoch {trainer.epoch}, update {trainer.update}")
        elif trainer.checkpoint_path.exists():
            sys.exit(f"{trainer.checkpoint_path} exists: pass resume=true to continue, or another run_dir")
        started = time.monotonic()
        try:
            trainer.fit()
        except (NonFiniteLossError, RankFailureError) as err:
            sys.exit(f"error: {err}")
        trained = {"train_minutes": (time.monotonic() - started) / 60, "updates": trainer.update}
        print(f"trained {trainer.epoch} epochs, {trainer.update} updates; checkpoint {trainer.checkpoint_path}")
        if world is not None:  # rank 0 alone evaluates
            trainer.close()
            torch.distributed.destroy_process_group()
            if not world.is_main:
                return
    metrics = evaluate(q, pi, dataset, run_dir, max_trajectories=cfg.eval.max_trajectories,
                       num_plot=cfg.eval.num_plot, max_embedding_points=cfg.eval.max_embedding_points,
                       device=device, seed=cfg.seed, high_level=eta)
    if not cfg.checkpoint:
        metrics.update(trained)
        (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=1, sort_keys=True))
    print(f"held-out metrics ({metrics['split']} split; docs/evaluation.md defines each):\n{metric_table(metrics)}")
    print("written:\n" + "\n".join(f"  {p}" for p in written_files(run_dir)))


if __name__ == "__main__":
    main()
