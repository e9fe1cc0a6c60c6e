"""Scaling past one process, measured in one run: DDP training, multi-worker collection, equivalence.

    python benchmarks/scaling.py                      # all three parts (run it on a quiet machine)
    python benchmarks/scaling.py --parts equivalence  # just the 2-rank vs 1-process check

Prints (1) training timesteps/s of ``recipes/tvi_offline.py``'s trainer with 1 and 2 DDP ranks
(``torchrun``, gloo on CPU; the exact estimator, the recipe's default sizes, global batch 32);
(2) collection env steps/s of the hier_ddpg collector with 1 and 2 workers next to the raw
robosuite step rate, the median of ``--repeats`` measurements of each; (3) the equivalence of
2-rank DDP with one process, both estimators: the largest relative difference of every logged
loss over the first 20 updates, and whether the parameters are identical across ranks.

The equivalence reference is one process holding the whole global batch. The losses sample (z,
and b for REINFORCE) from each process's own RNG stream, so a plain single-process run draws
other noise than the two ranks: the reference computes the global batch's per-step mean loss
(and the loss's running state) as one gradient step, drawing each rank's half of the rows from
the stream that rank uses. It is the mathematical object DDP must reproduce, so the two agree
to float rounding. ``python benchmarks/scaling.py worker ...`` is one rank's program (under
``torchrun``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from tvi_utils import join_world, make_dataset, make_trainer  # noqa: E402

from tvirl.data.sampler import TrajectoryBatcher  # noqa: E402
from tvirl.trainers import TVITrainer, loss_state_buffers, sampling_seed  # noqa: E402

#: tiny sizes for the equivalence check (fast enough for a test)
TINY = ["train=smoke", "train.batch_size=4", "train.max_length=30", "data.params.num_trajectories=24",
        "data.name=tiny", "model.hidden_size=8", "model.z_dim=4", "logger.backend=", "threads=1"]
#: 20 updates: exact = 4 joint epochs of 5; reinforce = 1 pretraining + 3 joint epochs of 5
ESTIMATORS = {"exact": ["model.estimator=exact", "train.joint_epochs=4", "train.batches_per_epoch=5"],
              "reinforce": ["preset=paper", "model.num_layers=1", "model.hidden_size=8", "model.z_dim=4",
                            "train.pretrain_epochs=1", "train.joint_epochs=3", "train.batches_per_epoch=5"]}
#: the speed measurement: the recipe's defaults (exact estimator), a 400-trajectory synthetic set
SPEED = ["logger.backend=", "threads=1", "data.params.num_trajectories=400", "data.name=synthetic_400"]


def config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        return compose("tvi_offline", overrides=overrides)


class RecordingLogger:
    """Keeps every ``log_scalar`` call: ``values[step][name]`` (the trainer logs every update)."""

    def __init__(self) -> None:
        self.values: dict[int, dict[str, float]] = {}

    def log_scalar(self, name: str, value: float, step: int) -> None:
        if not name.startswith("epoch/"):
            self.values.setdefault(step, {})[name] = float(value)


def flat_params(modules) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for m in modules for p in m.parameters()])


# ----------------------------------------------------------------------------- one rank
def worker(args) -> None:
    """One rank (or the only process): train, record, write rank 0's results to ``--out``."""
    torch.set_num_threads(1)
    cfg = config([*args.overrides, f"run_dir={args.run_dir}"])
    torch.manual_seed(cfg.seed)
    world, device, run_dir = join_world(cfg, torch.device("cpu"))
    dataset = make_dataset(cfg, world)
    trainer, (q, pi, eta) = make_trainer(cfg, dataset, run_dir, device, world)
    rank0 = world is None or world.is_main
    out: dict = {"world_size": 1 if world is None else world.size}
    if args.mode == "equivalence":
        trainer.logger, trainer.log_every = (RecordingLogger() if rank0 else None), 1
        trainer.fit()
        out["losses"] = trainer.logger.values if rank0 else None
        params = flat_params(trainer.modules.values())
        if world is not None:
            gathered = [torch.zeros_like(params) for _ in range(world.size)]
            torch.distributed.all_gather(gathered, params)
            out["rank_param_max_abs_diff"] = max(float((g - params).abs().max()) for g in gathered)
        if rank0:
            torch.save(params, Path(args.out).with_suffix(".params.pt"))
    else:
        loss = trainer.joint_loss
        warm, timed, steps, start = 3, 0, 0, None
        while timed < args.updates:
            for batch in trainer.batcher:
                if warm == 0 and start is None:
                    start = time.perf_counter()
                trainer.step(loss, batch)
                if start is None:
                    warm -= 1
                    continue
                steps += int(batch.get(("collector", "mask")).sum())
                timed += 1
                if timed == args.updates:
                    break
        seconds = time.perf_counter() - start
        total = torch.tensor([float(steps)])
        if world is not None:
            torch.distributed.all_reduce(total)
        out.update(timesteps_per_s=float(total) / seconds, updates=timed, seconds=seconds)
    if world is not None:
        trainer.close()
        torch.distributed.destroy_process_group()
    if rank0:
        Path(args.out).write_text(json.dumps(out))


def launch(world_size: int, mode: str, overrides: list[str], run_dir: Path, updates: int = 0,
           timeout: float = 600) -> dict:
    """Run :func:`worker` on ``world_size`` ranks under torchrun; rank 0's results."""
    out = run_dir.with_suffix(".json")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world_size}",
           __file__, "worker", "--mode", mode, "--run-dir", str(run_dir), "--out", str(out),
           "--updates", str(updates), "--overrides", *overrides]
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"{world_size}-rank {mode} run failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}")
    return json.loads(out.read_text())


# ----------------------------------------------------------------------------- the reference
class _Shards:
    """The shard batchers of every rank, iterated together (one tuple per global batch)."""

    def __init__(self, batchers: list[TrajectoryBatcher]) -> None:
        self.batchers = batchers

    @property
    def epoch(self) -> int:
        return self.batchers[0].epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        for b in self.batchers:
            b.epoch = value

    def __len__(self) -> int:
        return len(self.batchers[0])

    def __iter__(self):
        return zip(*self.batchers)


class NoiseMatchedTrainer(TVITrainer):
    """One process, one gradient step per global batch, each rank's rows drawn from that rank's
    RNG stream and the loss state updated from the global batch (see the module docstring)."""

    def match(self, batchers: list[TrajectoryBatcher], seed: int) -> None:
        """Step on ``batchers`` (one per rank) with the ranks' RNG streams."""
        self.batcher, world_size = _Shards(batchers), len(batchers)
        self.rng = []
        for rank in range(world_size):
            torch.manual_seed(sampling_seed(seed, rank))
            self.rng.append(torch.get_rng_state())

    def step(self, loss_module, shards) -> dict[str, float]:
        counts = [b.get(("collector", "mask")).sum().float() for b in shards]
        total_count = sum(counts)
        everything = loss_state_buffers(loss_module, self.modules.values(), floating=False)
        state = [b.clone() for b in everything]  # every rank starts from the same state
        buffers = loss_state_buffers(loss_module, self.modules.values())
        merged = [torch.zeros_like(b) for b in buffers]
        total, values = 0.0, {}
        for rank, (batch, count) in enumerate(zip(shards, counts)):
            for b, s in zip(everything, state):
                b.copy_(s)
            torch.set_rng_state(self.rng[rank])
            losses = self._forward(loss_module, batch)
            self.rng[rank] = torch.get_rng_state()
            share = count / total_count
            total = total + self._total(losses) * share
            for k, v in losses.items():
                if v.numel() == 1:
                    values[k] = values.get(k, 0.0) + float(v.detach()) * float(share)
            for m, b in zip(merged, buffers):
                m += b * share
        for b, m in zip(buffers, merged):
            b.copy_(m)
        self._apply(total)
        return values


def reference(overrides: list[str], run_dir: Path, world_size: int = 2) -> tuple[dict, torch.Tensor]:
    """The noise-matched single-process run: its per-update losses and final parameters."""
    torch.set_num_threads(1)
    cfg = config([*overrides, f"run_dir={run_dir}"])
    torch.manual_seed(cfg.seed)
    dataset = make_dataset(cfg)
    trainer, _ = make_trainer(cfg, dataset, run_dir, torch.device("cpu"))
    trainer.__class__ = NoiseMatchedTrainer  # the recipe's trainer, stepping the reference way
    trainer.match([TrajectoryBatcher(dataset, "train", cfg.train.batch_size, cfg.train.max_length, seed=cfg.seed,
                                     num_shards=world_size, shard=rank) for rank in range(world_size)], cfg.seed)
    trainer.logger, trainer.log_every, trainer.progress = RecordingLogger(), 1, False
    trainer.fit()
    return trainer.logger.values, flat_params(trainer.modules.values())


def equivalence(estimator: str, root: Path) -> dict:
    """2-rank DDP against the reference: the largest relative loss difference over the updates."""
    overrides = [*TINY, *ESTIMATORS[estimator]]
    ddp = launch(2, "equivalence", overrides, root / f"ddp_{estimator}")
    ref, ref_params = reference(overrides, root / f"ref_{estimator}")
    ddp_params = torch.load(root / f"ddp_{estimator}.params.pt")
    losses = {int(k): v for k, v in ddp["losses"].items()}
    worst = 0.0
    for step, values in ref.items():
        for name, value in values.items():
            if name.split("/")[-1].startswith("loss_"):
                other = losses[step][name]
                worst = max(worst, abs(other - value) / max(abs(value), 1e-3))
    return {"estimator": estimator, "updates": len(ref), "same_updates": sorted(ref) == sorted(losses),
            "max_rel_loss_diff": worst, "rank_param_max_abs_diff": ddp["rank_param_max_abs_diff"],
            "param_max_abs_diff_vs_reference": float((ddp_params - ref_params).abs().max())}


# ----------------------------------------------------------------------------- collection
def collection(frames: int, repeats: int, frames_per_batch: int, task: str) -> dict:
    """Median env steps/s of the raw env and of 1- and 2-worker collectors (interleaved repeats)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from collector_throughput import collector_rate, config as collector_config, raw_rate
    from hier_ddpg_utils import env_factory, make_exploration

    from tvirl.envs import RobosuiteEnv
    from tvirl.modules import TVIModelConfig
    from tvirl.rl import DeterministicActor, FlatActor, JointSpaceMap

    torch.set_num_threads(1)
    cfg = collector_config(argparse.Namespace(task=task, max_steps=500, frames_per_batch=frames_per_batch))
    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    probe = RobosuiteEnv(task)
    context_dim = probe.observation_spec["robot_state"].shape[-1] + probe.observation_spec["object_state"].shape[-1]
    probe.close()
    actor = DeterministicActor(FlatActor(8, 8, joint_map, hidden_size=TVIModelConfig.hidden_size,
                                         num_layers=TVIModelConfig.num_layers, context_dim=context_dim))
    env_fn = env_factory(cfg, joint_map, actor.make_tensordict_primer())
    policy = make_exploration(cfg, actor, env_fn().action_spec, "cpu")
    rates: dict[str, list[float]] = {"raw": [], "1 worker": [], "2 workers": []}
    for _ in range(repeats):
        rates["raw"].append(raw_rate(task, frames))
        rates["1 worker"].append(collector_rate(cfg, policy, env_fn, 1, frames))
        rates["2 workers"].append(collector_rate(cfg, policy, env_fn, 2, frames))
    return {k: {"median": statistics.median(v), "all": v} for k, v in rates.items()}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        parser = argparse.ArgumentParser()
        parser.add_argument("worker")
        parser.add_argument("--mode", choices=["equivalence", "speed"], required=True)
        parser.add_argument("--run-dir", required=True)
        parser.add_argument("--out", required=True)
        parser.add_argument("--updates", type=int, default=20)
        parser.add_argument("--overrides", nargs="*", default=[])
        return worker(parser.parse_args())
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", nargs="+", default=["training", "collection", "equivalence"],
                        choices=["training", "collection", "equivalence"])
    parser.add_argument("--updates", type=int, default=30, help="timed training updates per world size")
    parser.add_argument("--frames", type=int, default=1000, help="timed frames per collection measurement")
    parser.add_argument("--frames-per-batch", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--task", default="Lift")
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; torch threads 1 per process")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        os.environ.setdefault("TVIRL_DATA_ROOT", str(root / "datasets"))
        if "training" in args.parts:
            speeds = {}
            for world_size in (1, 2):
                runs = [launch(world_size, "speed", SPEED, root / f"speed{world_size}_{k}", args.updates)
                        for k in range(args.repeats)]
                speeds[world_size] = statistics.median(r["timesteps_per_s"] for r in runs)
                print(f"training, {world_size} rank(s): {speeds[world_size]:8.1f} timesteps/s (median of "
                      f"{args.repeats}: {[round(r['timesteps_per_s'], 1) for r in runs]})")
            print(f"training speed-up, 2 ranks: {speeds[2] / speeds[1]:.2f}x")
        if "collection" in args.parts:
            rates = collection(args.frames, args.repeats, args.frames_per_batch, args.task)
            for name, r in rates.items():
                print(f"collection, {name:10s}: {r['median']:8.1f} env steps/s (median of {args.repeats}: "
                      f"{[round(x, 1) for x in r['all']]})")
            print(f"collection speed-up, 2 workers: {rates['2 workers']['median'] / rates['1 worker']['median']:.2f}x")
        if "equivalence" in args.parts:
            for estimator in ESTIMATORS:
                print("equivalence:", json.dumps(equivalence(estimator, root)))


if __name__ == "__main__":
    main()
