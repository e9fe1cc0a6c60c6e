"""Data-parallel TVI training: sharded batches, 2-rank DDP against one process, the recipe under
torchrun (resumed with another world size), and a rank killed mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tvirl.checkpoint import load_checkpoint
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import load_dataset

from conftest import ROOT, SYNTHETIC_SMALL

TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
RECIPE = str(ROOT / "recipes" / "tvi_offline.py")
TINY = ["train=smoke", "train.batch_size=4", "train.max_length=30", "data.params.num_trajectories=24",
        "data.name=tiny", "model.hidden_size=8", "model.z_dim=4", "threads=1", "eval.max_trajectories=2",
        "eval.max_embedding_points=50"]


def env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}


def test_shards_are_disjoint_parts_of_the_same_global_batches(data_root: Path) -> None:
    dataset = load_dataset(dict(SYNTHETIC_SMALL))
    whole = TrajectoryBatcher(dataset, "train", 5, 30, seed=3)
    shards = [TrajectoryBatcher(dataset, "train", 5, 30, seed=3, num_shards=2, shard=r) for r in range(2)]
    full, rest = divmod(whole.num_windows, 5)
    assert len(shards[0]) == len(shards[1]) == full + (rest >= 2)
    for _ in range(2):  # two epochs: new permutations, the same on every rank
        for batch, *parts in zip(whole, *shards):
            rows = batch.shape[0]  # 5, and 4 in the last batch (79 windows)
            assert [p.shape[0] for p in parts] == [(rows + 1) // 2, rows // 2]
            obs = batch.get("observation")[:, 0]
            got = torch.cat([p.get("observation")[:, 0] for p in parts])
            torch.testing.assert_close(got, obs)  # rank 0 the first rows, rank 1 the rest: disjoint, complete
    with pytest.raises(ValueError, match="smaller than num_shards"):
        TrajectoryBatcher(dataset, "train", 1, 30, num_shards=2, shard=0)


@pytest.mark.parametrize("estimator", ["exact", "reinforce"])
def test_two_ranks_give_the_losses_of_one_process(data_root: Path, tmp_path: Path, benchmark_script,
                                                  estimator: str) -> None:
    """20 updates, global batch 4: every logged loss matches the single-process global-batch step
    (noise drawn per rank, see benchmarks/scaling.py); the ranks' parameters are identical."""
    result = benchmark_script("scaling").equivalence(estimator, tmp_path)
    assert result["updates"] == 20 and result["same_updates"]
    assert result["max_rel_loss_diff"] < 1e-4, result
    assert result["rank_param_max_abs_diff"] == 0.0
    assert result["param_max_abs_diff_vs_reference"] < 1e-4, result


def test_recipe_under_torchrun_then_resumed_on_one_process(data_root: Path, tmp_path: Path) -> None:
    """The CI smoke: 2 gloo ranks train and rank 0 alone writes; a 1-process resume re-shards."""
    run_dir = tmp_path / "run"
    cmd = [*TORCHRUN, "--nproc_per_node=2", RECIPE, *TINY, "train.batches_per_epoch=3", "train.joint_epochs=1",
           f"run_dir={run_dir}"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env(), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("rank 0 of 2") == 1 and done.stdout.count("rank 1 of 2") == 1
    assert done.stdout.count("held-out metrics") == 1  # rank 0 alone evaluates
    state = load_checkpoint(run_dir)
    assert state["progress"] == {"epoch": 1, "update": 3}
    assert state["distributed"]["world_size"] == 2 and len(state["distributed"]["rng"]) == 2
    assert (run_dir / "metrics.json").is_file() and len(list((run_dir / "logs").iterdir())) == 1

    resumed = subprocess.run([sys.executable, RECIPE, *TINY, "train.batches_per_epoch=3", "train.joint_epochs=2",
                              f"run_dir={run_dir}", "resume=true"], capture_output=True, text=True, env=env(),
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "written by 2 rank(s), this run has 1" in resumed.stdout and "re-sharded" in resumed.stdout
    assert load_checkpoint(run_dir)["progress"] == {"epoch": 2, "update": 6}


def _rank_pid(launcher: int, local_rank: int) -> int | None:
    """The pid of the torchrun worker with ``LOCAL_RANK=local_rank`` (a child of the launcher)."""
    children = Path(f"/proc/{launcher}/task/{launcher}/children").read_text().split()
    for pid in children:
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"LOCAL_RANK={local_rank}".encode() in environ:
            return int(pid)
    return None


def test_a_killed_rank_ends_the_run_with_a_message_and_the_checkpoint_intact(data_root: Path,
                                                                           tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    cmd = [*TORCHRUN, "--nproc_per_node=2", RECIPE, *TINY, "train.batches_per_epoch=2", "train.joint_epochs=100000",
           f"run_dir={run_dir}", "logger.backend="]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "checkpoint.pt").is_file() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert (run_dir / "checkpoint.pt").is_file(), "no checkpoint was written"
        time.sleep(1.0)  # a few more epochs
        victim = _rank_pid(proc.pid, 1)
        assert victim is not None
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "lost contact with the other ranks" in stderr or "stopped by the launcher" in stderr, stderr[-3000:]
    assert "is intact" in stderr or "the last good checkpoint is" in stderr
    state = load_checkpoint(run_dir)  # loads: written atomically, never half-way
    assert state["progress"]["epoch"] >= 1 and state["distributed"]["world_size"] == 2
