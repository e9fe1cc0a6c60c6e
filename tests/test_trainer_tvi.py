"""The TVI trainer: checkpoint round trip, exact resume, the NaN stop; and the recipe's smoke run."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from tvirl.checkpoint import load_checkpoint, load_tvi, save_checkpoint
from tvirl.modules import TVIModelConfig, model_config_from_hydra
from tvirl.trainers import NonFiniteLossError

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from tvi_utils import make_dataset, make_trainer  # noqa: E402

TINY = [
    "train=smoke", "train.batches_per_epoch=2", "train.batch_size=4", "train.max_length=30",
    "data.params.num_trajectories=24", "data.name=tiny", "model.hidden_size=8", "model.z_dim=4",
    "logger.backend=", "train.pretrain_epochs=1", "train.joint_epochs=2",
]


def tiny_trainer(run_dir: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        cfg = compose("tvi_offline", overrides=[*TINY, f"run_dir={run_dir}", *overrides])
    trainer, modules = make_trainer(cfg, make_dataset(cfg), run_dir, torch.device("cpu"))
    trainer.progress = False
    return trainer, modules


def params(modules) -> list[torch.Tensor]:
    return [p.detach().clone() for m in modules for p in m.parameters()]


@pytest.mark.parametrize("preset, epochs", [("preset=paper", 3), ("model.estimator=exact", 2), ("preset=amortised", 2)])
def test_checkpoint_round_trip_and_exact_resume(data_root: Path, tmp_path: Path, preset: str, epochs: int) -> None:
    """paper: 1 pretraining + 2 joint epochs; exact: 2 joint epochs (no pretraining)."""
    torch.manual_seed(0)
    full, full_modules = tiny_trainer(tmp_path / "full", preset)
    full.fit()
    assert (full.epoch, full.update) == (epochs, 2 * epochs)

    torch.manual_seed(0)
    first, _ = tiny_trainer(tmp_path / "split", preset, "train.joint_epochs=1")
    first.fit()
    assert (first.epoch, first.update) == (epochs - 1, 2 * epochs - 2)
    second, resumed_modules = tiny_trainer(tmp_path / "split", preset)
    assert second.resume() and (second.epoch, second.update) == (epochs - 1, 2 * epochs - 2)
    second.fit()
    assert (second.epoch, second.update) == (epochs, 2 * epochs)
    for a, b in zip(params(full_modules), params(resumed_modules)):
        torch.testing.assert_close(a, b)  # identical to the uninterrupted run

    state = load_checkpoint(tmp_path / "full")  # weights_only=True loading
    assert state["progress"] == {"epoch": epochs, "update": 2 * epochs}
    tvi = load_tvi(tmp_path / "full" / "checkpoint.pt")
    for a, b in zip(params((tvi.q, tvi.pi, tvi.eta)), params(full_modules)):
        torch.testing.assert_close(a, b)
    dataset = tvi.dataset.open()
    assert tvi.dataset.name == dataset.dataset_id == "tiny"
    assert tvi.config == model_config_from_hydra(tvi.state["config"]["recipe"], dataset.metadata)
    assert (tvi.config.hidden_size, tvi.config.z_dim) == (8, 4)
    assert tvi.normalisation == dataset.metadata["preprocessing"]
    assert [step["name"] for step in tvi.normalisation] == ["normalize", "state_difference_actions"]


def test_a_checkpoint_written_before_the_config_loads(data_root: Path, tmp_path: Path) -> None:
    trainer, modules = tiny_trainer(tmp_path / "new")
    state = copy.deepcopy(trainer.state_dict())
    model = state["config"]["model"]
    lengths = model.pop("option_lengths")
    model.update(hidden=model.pop("hidden_size"), layers=model.pop("num_layers"),
                 min_length=lengths["min"], max_length=lengths["max"])  # the old make_tvi_modules kwargs
    state["config"]["dataset"] = {k: state["config"]["dataset"][k] for k in ("name", "request")}
    save_checkpoint(state, tmp_path / "old" / "checkpoint.pt")
    tvi = load_tvi(tmp_path / "old")
    assert tvi.config == TVIModelConfig.from_dict(trainer.config["model"]) and tvi.normalisation is None
    for a, b in zip(params((tvi.q, tvi.pi, tvi.eta)), params(modules)):
        torch.testing.assert_close(a, b)
    assert tvi.dataset.open().dataset_id == "tiny"


def test_schedule_hooks_get_the_joint_epoch(data_root: Path, tmp_path: Path) -> None:
    trainer, (q, _, _) = tiny_trainer(tmp_path / "hooks", "preset=paper")  # the REINFORCE schedules
    seen = []
    trainer.schedules.append(seen.append)
    trainer.fit()
    assert seen == [0, 0, 1]  # pretraining, then joint epochs 0 and 1
    assert q.epsilon == pytest.approx(0.3 - 0.25 / 30)  # the recipe's epsilon hook: 0.3 -> 0.05 over 30
    assert trainer.joint_loss.option_weight == 0.01  # still in the 5-epoch warm-up
    resumed, (q2, _, _) = tiny_trainer(tmp_path / "hooks", "preset=paper")
    assert resumed.resume() and "losses" in load_checkpoint(tmp_path / "hooks")
    assert list(load_checkpoint(tmp_path / "hooks")["losses"]["joint"]) == ["baseline", "_previous"]
    torch.testing.assert_close(resumed.joint_loss.baseline.mean, trainer.joint_loss.baseline.mean)


def test_exact_annealing_hooks_lower_the_temperature_to_one(data_root: Path, tmp_path: Path) -> None:
    """loss.temperature T0 → 1 linearly over loss.temperature_until of the joint epochs (here 4 of
    them: 2 epochs to 1), set on the joint loss by the trainer's hooks; T0 = 1 adds no hook."""
    trainer, _ = tiny_trainer(tmp_path / "anneal", "loss.temperature=5", "loss.temperature_until=0.5",
                              "train.joint_epochs=4")
    seen = []
    trainer.schedules.append(lambda epoch: seen.append(trainer.joint_loss.temperature))
    trainer.fit()
    assert seen == [5.0, 3.0, 1.0, 1.0]
    plain, _ = tiny_trainer(tmp_path / "plain", "loss.temperature=1", "loss.type_mixing=0",  # primitives mix types too
                            "loss.length_start=null", "loss.type_splitting=null",  # grow options, split types
                            "loss.type_merging=null", "loss.type_cutting=null")  # merge and cut them
    assert plain.schedules == [] and plain.joint_loss.temperature == 1.0


def test_type_splitting_hook_is_on_by_default_over_its_epochs_with_the_trainer_s_optimizer(
        data_root: Path, tmp_path: Path) -> None:
    from tvirl.trainers import TypeSplitting

    trainer, _ = tiny_trainer(tmp_path / "split", "train.joint_epochs=10", "loss.type_split_noise=0.3",
                              "loss.type_split_threshold=0.5")
    hooks = [hook for hook in trainer.schedules if isinstance(hook, TypeSplitting)]
    assert len(hooks) == 1
    hook = hooks[0]
    assert (hook.first, hook.last, hook.noise, hook.threshold) == (3, 6, 0.3, 0.5)  # [0.3, 0.6) of 10 joint epochs
    for bad in ("0", "1.5"):
        with pytest.raises(ValueError, match=r"loss.type_split_threshold must be in \(0, 1\)"):
            tiny_trainer(tmp_path / "bad", f"loss.type_split_threshold={bad}")
    assert hook.optimizer is trainer.optimizer and hook.decoder is trainer.joint_loss.posterior.decoder
    # by default a type is dead by its prior; with type_split_on=options by its share of q's MAP options
    # on a fixed probe of training batches
    assert hook.usage is None
    torch.testing.assert_close(hook.shares(), torch.softmax(hook.decoder.type_logits.detach(), 0))
    on_options = [h for h in tiny_trainer(tmp_path / "options", "loss.type_split_on=options")[0].schedules
                  if isinstance(h, TypeSplitting)][0]
    share = on_options.shares()
    assert on_options.usage is not None and share.shape == (on_options.decoder.num_primitives,)
    torch.testing.assert_close(share.sum(), torch.tensor(1.0, dtype=share.dtype))
    torch.testing.assert_close(on_options.shares(), share)  # the same probe every call
    with pytest.raises(ValueError, match=r"loss.type_split_on must be 'options'"):
        tiny_trainer(tmp_path / "bad", "loss.type_split_on=steps")
    for bad in ("[0.6,0.3]", "[0.5]", "[0.2,1.5]"):
        with pytest.raises(ValueError, match=r"loss.type_splitting must be \[from, until\]"):
            tiny_trainer(tmp_path / "bad", f"loss.type_splitting={bad}")


def test_type_merging_hook_is_on_by_default_over_its_epochs_on_the_probe_with_the_trainer_s_optimizer(
        data_root: Path, tmp_path: Path) -> None:
    from tvirl.trainers import TypeMerging

    trainer, _ = tiny_trainer(tmp_path / "merge", "train.joint_epochs=10")  # on by default over [0.6, 1.0)
    (hook,) = [h for h in trainer.schedules if isinstance(h, TypeMerging)]
    assert (hook.first, hook.last, hook.stride) == (6, 10, 1) and hook.optimizer is trainer.optimizer
    long = [h for h in tiny_trainer(tmp_path / "long", "train.joint_epochs=300")[0].schedules
            if isinstance(h, TypeMerging)][0]
    assert (long.first, long.last, long.stride) == (180, 300, 12)  # about 10 probes over a long window
    assert hook.posterior is trainer.joint_loss.posterior and sum(b.shape[0] for b in hook.probe) > 0
    log_z, counts, pairs = hook._evaluate()
    assert math.isfinite(log_z) and counts.shape == (hook.posterior.decoder.num_primitives,) and counts.sum() > 0
    for segments in pairs.values():  # joined pairs fit an option
        assert all(hook.posterior.min_length <= len(seg) <= hook.posterior.max_length for seg in segments)
    for bad in ("[0.9,0.3]", "[0.5]"):
        with pytest.raises(ValueError, match=r"loss.type_merging must be \[from, until\]"):
            tiny_trainer(tmp_path / "bad", f"loss.type_merging={bad}")


def test_type_cutting_hook_is_on_by_default_beside_the_merges(data_root: Path, tmp_path: Path) -> None:
    from tvirl.trainers import TypeCutting, TypeMerging

    trainer, _ = tiny_trainer(tmp_path / "cut", "train.joint_epochs=10")  # on by default over [0.6, 1.0)
    (hook,) = [h for h in trainer.schedules if isinstance(h, TypeCutting)]
    (merge,) = [h for h in trainer.schedules if isinstance(h, TypeMerging)]
    assert (hook.first, hook.last, hook.stride) == (6, 10, 1) and hook.optimizer is trainer.optimizer
    assert hook.probe is not merge.probe and len(hook.probe) == len(merge.probe)
    log_z, counts, long = hook._evaluate()
    assert math.isfinite(log_z) and counts.sum() > 0
    for segments in long.values():  # options long enough for two
        assert all(len(seg) >= 2 * hook.posterior.min_length for seg in segments)
    assert not [h for h in tiny_trainer(tmp_path / "off", "loss.type_cutting=null")[0].schedules
                if isinstance(h, TypeCutting)]
    with pytest.raises(ValueError, match=r"loss.type_cutting must be \[from, until\]"):
        tiny_trainer(tmp_path / "bad", "loss.type_cutting=[0.9,0.3]")


def test_nan_loss_stops_and_keeps_last_good_checkpoint(data_root: Path, tmp_path: Path, monkeypatch) -> None:
    trainer, _ = tiny_trainer(tmp_path / "nan", "preset=paper", "train.joint_epochs=2")
    trainer.pretrain_epochs, trainer.joint_epochs = 1, 0
    trainer.fit()
    saved = trainer.checkpoint_path.read_bytes()
    trainer.joint_epochs = 2
    real_forward = type(trainer.joint_loss).forward

    def poisoned(self, tensordict):
        out = real_forward(self, tensordict)
        out["loss_low_level"] = out["loss_low_level"] * float("nan")
        return out

    monkeypatch.setattr(type(trainer.joint_loss), "forward", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"loss_low_level became nan at epoch 1, update 2.*checkpoint.pt"):
        trainer.fit()
    assert trainer.checkpoint_path.read_bytes() == saved


@pytest.mark.slow
@pytest.mark.parametrize("preset, epochs", [(None, 2), ("amortised", 2), ("paper", 3), ("csl", 3)])
def test_smoke_recipe_writes_metrics_and_plots(data_root: Path, tmp_path: Path, preset: str | None, epochs: int) -> None:
    """The default recipe and every preset run train=smoke end to end, resume and re-evaluate."""
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(RECIPES / "tvi_offline.py"), "train=smoke", f"run_dir={run_dir}",
           "data.params.num_trajectories=200", "data.name=smoke", *([f"preset={preset}"] if preset else []),
           "train.max_minutes=10"]
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["split"] == "test" and metrics["num_trajectories"] == 20
    for key in ("reconstruction_mse", "boundary_f1", "nmi", "ari", "mean_option_length"):
        assert key in metrics and metrics[key] == metrics[key]  # present and not NaN
    assert ("log_z_per_step" in metrics) == (preset in (None, "amortised"))  # the exact estimator's log Z
    bounds = load_checkpoint(run_dir)["config"]["model"]["option_lengths"]  # derived from the data (or a preset)
    assert bounds["min"] <= metrics["mean_option_length"] <= bounds["max"]  # the option-length bounds hold
    by_tolerance = metrics["boundary_f1_by_tolerance"]
    assert by_tolerance["2"] == metrics["boundary_f1"] and by_tolerance["8"] >= by_tolerance["1"]
    for png in ("option_embedding.png", "reconstructions.png", "skill_clusters.png"):
        assert (run_dir / png).read_bytes()[:4] == b"\x89PNG"
    # the first-run output: where it writes, the data, the tools to look closer, the table, the files
    out = done.stdout
    assert f"run directory: {run_dir.resolve()}" in out and "trajectories 200  (train 180, test 20)" in out
    assert "tvirl-data summary smoke" in out and "tvirl-data plot smoke --episode 0" in out
    table = out.split("held-out metrics (test split")[1]
    assert f"boundary_f1 {metrics['boundary_f1']:.4g}".replace(" ", "") in table.replace(" ", "")
    assert all(f"  {run_dir / name}" in out for name in ("reconstructions.png", "metrics.json", "checkpoint.pt"))
    assert "left=" in done.stderr and "loss_" in done.stderr  # the progress bar: loss terms, time left in the budget
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode != 0 and "pass resume=true" in again.stderr
    resumed = subprocess.run(cmd + ["resume=true"], capture_output=True, text=True, env=env, timeout=600)
    assert resumed.returncode == 0 and "resumed from" in resumed.stdout and f"at epoch {epochs}" in resumed.stdout
    # evaluating the saved checkpoint alone (no data overrides: it uses its own) gives the same metrics
    evaluated = subprocess.run(cmd[:2] + [f"run_dir={tmp_path / 'eval'}", f"checkpoint={run_dir}", "train=smoke"],
                               capture_output=True, text=True, env=env, timeout=600)
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["boundary_f1"] == metrics["boundary_f1"]


def test_exact_dp_without_a_finite_path_stops_and_keeps_the_checkpoint(data_root: Path, tmp_path: Path,
                                                                        monkeypatch) -> None:
    trainer, (q, _, _) = tiny_trainer(tmp_path / "dp", "model.estimator=exact", "train.joint_epochs=1")
    trainer.fit()
    saved = trainer.checkpoint_path.read_bytes()
    trainer.joint_epochs = 2
    real = type(q).segment_scores

    def poisoned(self, tensordict, sample=True):
        parts = real(self, tensordict, sample)
        parts["score"] = parts["score"] * float("nan")
        return parts

    monkeypatch.setattr(type(q), "segment_scores", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"option DP of row 0 .* breaks at step .*epoch 1, update 2.*checkpoint.pt"):
        trainer.fit()
    assert trainer.checkpoint_path.read_bytes() == saved


SHARED_CMU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "cmu_subject01"


@pytest.mark.skipif(not SHARED_CMU.is_dir(), reason="shared CMU data absent")
def test_recipe_without_held_out_data_names_clip_frames(data_root: Path, tmp_path: Path) -> None:
    """The shared 200-frame take is too short to clip automatically: the recipe stops before
    training, naming the setting that helps."""
    cmd = [sys.executable, str(RECIPES / "tvi_offline.py"), "data=mocap", f"data.path={SHARED_CMU}",
           f"run_dir={tmp_path / 'run'}", "train=smoke"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode != 0 and "(1 in all)" in done.stderr
    assert "data.params.clip_frames=N" in done.stderr and "data.split.test_fraction" in done.stderr
    assert "mocap-cmu_subject01-" in done.stdout and not (tmp_path / "run" / "checkpoint.pt").exists()


def test_length_curriculum_hook_grows_the_longest_option_to_the_bound(data_root: Path, tmp_path: Path) -> None:
    """loss.length_start × the shortest option → the longest over loss.length_until of the joint
    epochs, set on the posterior by the trainer's hooks (on by default); off (no hook) when
    length_start is null."""
    trainer, _ = tiny_trainer(tmp_path / "curriculum", "model.option_length=[3,15]", "loss.length_start=2",
                              "loss.length_until=0.5", "train.joint_epochs=4")
    posterior = trainer.joint_loss.posterior
    seen = []
    trainer.schedules.append(lambda epoch: seen.append(posterior.length_limit))
    trainer.fit()
    assert seen == [6, 10, 15, 15]  # 6 → 15 over 2 epochs (10.5 rounds to 10)
    default, _ = tiny_trainer(tmp_path / "default", "model.option_length=[3,15]")
    assert [hook.name for hook in default.schedules if hasattr(hook, "name")].count("length_limit") == 1
    plain, _ = tiny_trainer(tmp_path / "plain", "model.option_length=[3,15]", "loss.length_start=null")
    assert not any(getattr(hook, "name", None) == "length_limit" for hook in plain.schedules)
    plain.fit()
    assert plain.joint_loss.posterior.length_limit == 15


def test_whole_trajectories_by_default_with_the_batch_counted_in_windows(data_root: Path, tmp_path: Path) -> None:
    """train.max_length: null (the default) keeps every demonstration whole (a window's first step
    would be a forced option start); the batch then takes batch_size windows' worth of them, the
    median demonstration counting as the data.max_length windows it would be cut into."""
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        assert compose("tvi_offline").train.max_length is None
    trainer, _ = tiny_trainer(tmp_path / "whole", "train.max_length=null", "train.batch_size=6", "data.max_length=30")
    lengths = trainer.batcher._index.ge(0).sum(-1)
    stored = make_dataset_lengths(tmp_path)
    assert lengths.tolist() == stored.tolist()  # one row per whole training trajectory
    per_window = math.ceil(float(stored.median()) / 30)
    assert per_window >= 2 and trainer.batcher.batch_size == 6 // per_window
    assert trainer.batcher._data.shape[0] == int(stored.sum())
    windowed, _ = tiny_trainer(tmp_path / "cut", "train.max_length=30", "train.batch_size=6", "data.max_length=30")
    assert windowed.batcher.batch_size == 6 and int(windowed.batcher._index.ge(0).sum(-1).max()) <= 30


def make_dataset_lengths(tmp_path: Path) -> torch.Tensor:
    """The training split's trajectory lengths of the tiny dataset, read from the store."""
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        cfg = compose("tvi_offline", overrides=[*TINY, f"run_dir={tmp_path / 'lengths'}"])
    dataset = make_dataset(cfg)
    return dataset.episode_bounds[1][torch.as_tensor(dataset.split_ids("train"), dtype=torch.long)]


def test_held_out_log_z_per_step_is_the_log_likelihood_of_the_split_over_its_steps(data_root: Path,
                                                                                   tmp_path: Path) -> None:
    """``log_z_per_step``: log Z of every held-out trajectory (batched as the evaluation likes),
    summed and divided by the held-out steps — the same whatever the batch size."""
    from tvirl.data.sampler import TrajectoryBatcher
    from tvirl.eval.tvi import evaluate
    from tvirl.modules.semi_markov import log_partition

    trainer, (q, pi, _) = tiny_trainer(tmp_path / "run", "model.estimator=exact", "train.joint_epochs=1")
    trainer.fit()
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        dataset = make_dataset(compose("tvi_offline", overrides=[*TINY, f"run_dir={tmp_path / 'run'}"]))
    metrics = [evaluate(q, pi, dataset, tmp_path / f"eval{b}", batch_size=b, num_plot=0)["log_z_per_step"]
               for b in (3, 64)]
    batch = next(iter(TrajectoryBatcher(dataset, "test", 10_000, None, shuffle=False)))
    with torch.no_grad():
        parts = q.segment_scores(batch, sample=False)
        by_row = log_partition(parts["score"], parts["rows"], q.min_length)
    expected = float(by_row.sum() / parts["rows"].sum())
    assert metrics[0] == pytest.approx(expected, rel=1e-5) and metrics[1] == pytest.approx(expected, rel=1e-5)
    assert by_row.shape[0] == json.loads((tmp_path / "eval64" / "metrics.json").read_text())["num_trajectories"]
