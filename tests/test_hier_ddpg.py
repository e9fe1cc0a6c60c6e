"""The hier_ddpg recipe on robosuite Lift: TVI checkpoint loading, every method's smoke run,
resume, and the errors for bad input. A tiny TVI checkpoint is trained once per session on
three recorded scripted-expert Lift demonstrations."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.checkpoint import load_tvi
from tvirl.envs import RobosuiteEnv
from tvirl.modules import HierarchicalPolicy, TVIModelConfig
from tvirl.rl import (
    PI_DELTA,
    DeterministicActor,
    HierarchicalActor,
    IncompatibleCheckpointError,
    load_tvi_init,
)

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from hier_ddpg import run
from hier_ddpg_utils import (
    check_config,
    env_kwargs,
    env_signature,
    make_env,
    make_replay_buffer,
)
from lift_runs import ddpg_config, train_lift_tvi


@pytest.fixture(scope="session")
def tvi_run(tmp_path_factory) -> Path:
    """A TVI run dir trained (tiny sizes, a few updates, ``preset=paper``) on 3 recorded Lift demonstrations."""
    return train_lift_tvi(tmp_path_factory.mktemp("tvi"), "preset=paper")


def test_tvi_checkpoint_gives_the_offline_models_actions(tvi_run: Path):
    cfg = ddpg_config(tvi_run.parent / "unused", "method=tvi", f"checkpoint={tvi_run}")
    base = RobosuiteEnv(**env_kwargs(cfg))
    init = load_tvi_init(tvi_run, env_signature(base, cfg))
    actor = DeterministicActor(HierarchicalActor(init.eta, init.pi, init.joint_map))
    env = make_env(env_kwargs(cfg), init.joint_map, actor.make_tensordict_primer(), seed=3, base=base)
    with torch.no_grad():
        rollout = env.rollout(6, actor)
    obs = rollout["observation"]
    # the env feeds the realised normalised state difference as a_{t-1}, and the LSTM state is carried
    assert torch.equal(rollout["prev_action"][0], torch.zeros(8))
    assert torch.allclose(rollout["prev_action"][1:], obs[1:] - obs[:-1], atol=1e-6)
    for key in (("recurrent_state", "pi_h"), ("recurrent_state", "eta_c")):
        assert torch.equal(rollout[key][1:], rollout["next", key][:-1])
        assert rollout[key][1:].abs().sum() > 0
    # the offline model (load_tvi + HierarchicalPolicy) on the same inputs, step by step
    tvi = load_tvi(tvi_run)
    offline = HierarchicalPolicy(tvi.eta, tvi.pi)
    carried = rollout[0].select(("option", "prev_z"), ("option", "prev_b"), ("option", "steps"), "recurrent_state")
    assert all(v.float().abs().sum() == 0 for v in carried.values(True, True))  # the primer's zeros
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(rollout.shape[0]):
            step = rollout[t].select("observation", "context", "prev_action").update(carried)
            out = offline(step)
            assert torch.allclose(out["action"], rollout[t][PI_DELTA], atol=1e-6), t
            assert torch.equal(out["option", "b"], rollout[t]["option", "b"])
            carried = out["next"].exclude("prev_action")
    env.close()


@pytest.mark.parametrize("method", ["tvi", "flat_rl", "flat_il", "hrl", "hrl_init"])
def test_smoke_run_writes_metrics_and_curve(tvi_run: Path, tmp_path: Path, method: str):
    run_dir = tmp_path / method
    run(ddpg_config(run_dir, f"method={method}", f"checkpoint={tvi_run}"))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert [h["frames"] for h in metrics["history"]] == [0, 40, 80]
    assert metrics["final"]["frames"] == 80 and 0.0 <= metrics["final"]["eval/success_rate"] <= 1.0
    assert metrics["history"][-1]["train/updates"] == 20  # 0.25 updates per frame after 40 warm-up frames
    assert all(torch.isfinite(torch.tensor(h["eval/reward"])) for h in metrics["history"])
    # the critic's value of the first step next to the discounted return (shaped rewards >= 0, 20 steps)
    first, last = metrics["history"][0], metrics["history"][-1]
    for h in (first, last):
        assert 0.99 ** 19 * h["eval/reward"] - 1e-6 <= h["eval/discounted_return"] <= h["eval/reward"] + 1e-6
    assert first["eval/q_first_step"] != last["eval/q_first_step"]  # the evaluated critic is the trained one
    assert 0.0 < first["eval/mean_abs_action"] <= 1.0 and 0.0 <= first["eval/saturated_fraction"] <= 1.0
    assert metrics["info"]["model"]["hidden_size"] == 8  # every method takes the checkpoint's sizes
    assert (run_dir / "learning_curve.png").stat().st_size > 0
    if method in ("flat_il", "hrl_init"):
        first, last = metrics["info"]["bc_loss"]
        assert last < first


def test_resume_continues_with_buffer_and_step_count(tvi_run: Path, tmp_path: Path):
    run_dir = tmp_path / "resumed"
    run(ddpg_config(run_dir, "method=flat_rl", "collector.total_frames=40", "eval.every_frames=40"))
    first_part = make_replay_buffer(ddpg_config(run_dir, "collector.total_frames=40"), torch.device("cpu"))
    first_part.loads(run_dir / "replay_buffer")
    first_part = first_part[:]  # [workers, steps]
    with pytest.raises(FileExistsError, match="resume=true"):
        run(ddpg_config(run_dir, "method=flat_rl", "collector.total_frames=80"))
    with pytest.raises(ValueError, match="method='flat_rl', not 'hrl'"):
        run(ddpg_config(run_dir, "method=hrl", "collector.total_frames=80", "resume=true"))
    run(ddpg_config(run_dir, "method=flat_rl", "collector.total_frames=80", "eval.every_frames=40", "resume=true"))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert [h["frames"] for h in metrics["history"]] == [0, 40, 80]
    state = torch.load(run_dir / "state.pt", weights_only=True)
    assert state["frames"] == 80
    assert TVIModelConfig.from_dict(state["model"]).hidden_size == 16  # the actor's sizes (train=smoke)
    cfg = ddpg_config(run_dir, "method=flat_rl")
    buffer = make_replay_buffer(cfg, torch.device("cpu"))
    buffer.loads(run_dir / "replay_buffer")
    assert len(buffer) == 80  # 40 restored + 40 collected after resuming
    restored = buffer[:][:, :40]  # the budget grew, so the buffer did: the first run's steps come first
    assert torch.equal(restored["observation"], first_part["observation"])
    assert torch.equal(restored["collector", "traj_ids"], first_part["collector", "traj_ids"])


def test_bad_input_fails_before_training(tvi_run: Path, tmp_path: Path):
    with pytest.raises(ValueError, match="unknown method 'ddqn'"):
        run_checked(ddpg_config(tmp_path / "a", "method=ddqn"))
    with pytest.raises(ValueError, match="unknown task 'Lifts'"):
        run_checked(ddpg_config(tmp_path / "b", "env.task=Lifts"))
    with pytest.raises(ValueError, match="method=tvi needs checkpoint"):
        run_checked(ddpg_config(tmp_path / "c", "method=tvi"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        run_checked(ddpg_config(tmp_path / "d", "method=tvi", f"checkpoint={tmp_path / 'nope'}"))
    with pytest.raises(IncompatibleCheckpointError, match="context_dim"):  # Lift skills on PickPlaceCan
        run_checked(ddpg_config(tmp_path / "e", "method=tvi", f"checkpoint={tvi_run}", "env.task=PickPlaceCan"))
    with pytest.raises(IncompatibleCheckpointError, match="control_freq"):
        run_checked(ddpg_config(tmp_path / "f", "method=tvi", f"checkpoint={tvi_run}", "env.control_freq=10"))
    with pytest.raises(ValueError, match="must be 0 .* got 30 and 40"):  # 0 is the before-RL run, 30 < one batch
        run_checked(ddpg_config(tmp_path / "g", "method=flat_rl", "collector.total_frames=30"))
    assert not any((tmp_path / d / "state.pt").exists() for d in "abcdefg")


def run_checked(cfg) -> None:
    check_config(cfg)
    run(cfg)


def test_cli_reports_bad_input(tmp_path: Path):
    env = {**os.environ, "PYTHONPATH": str(RECIPES.parent), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(RECIPES / "hier_ddpg.py"), "train=smoke", "method=ddqn",
                           f"run_dir={tmp_path}"], capture_output=True, text=True, env=env, timeout=300, check=False)
    assert done.returncode != 0
    assert "error: unknown method 'ddqn'; expected one of ['tvi', 'flat_rl', 'flat_il', 'hrl', 'hrl_init']" in done.stderr


def test_evaluator_reports_returns_and_how_close_actions_are_to_their_bounds():
    from tensordict.nn import TensorDictModule
    from torch import nn

    from tvirl.rl import Evaluator

    class Constant(nn.Module):
        def __init__(self, value: float) -> None:
            super().__init__()
            self.value = value

        def forward(self, observation: torch.Tensor) -> torch.Tensor:
            return torch.full((*observation.shape[:-1], 8), self.value)

    env = RobosuiteEnv(task="Lift", max_steps=5, seed=0)
    evaluator = Evaluator(env, num_episodes=2, max_steps=5, seed=3)
    pushed = evaluator(TensorDictModule(Constant(0.95), in_keys=["observation"], out_keys=["action"]))
    gentle = evaluator(TensorDictModule(Constant(-0.5), in_keys=["observation"], out_keys=["action"]))
    env.close()
    assert pushed["eval/saturated_fraction"] == 1.0 and math.isclose(pushed["eval/mean_abs_action"], 0.95, rel_tol=1e-6)
    assert gentle["eval/saturated_fraction"] == 0.0 and math.isclose(gentle["eval/mean_abs_action"], 0.5, rel_tol=1e-6)
    assert pushed["eval/episodes"] == 2 and pushed["eval/reward"] >= 0.0 and "eval/q_first_step" not in pushed


def test_ddpg_diagnosis_rebuilds_the_runs_initial_and_final_actors(tvi_run: Path, tmp_path: Path, benchmark_script):
    diagnosis = benchmark_script("ddpg_diagnosis")
    rtg = diagnosis.discounted_return_to_go(torch.tensor([1.0, 0.0, 2.0]), 0.5)
    assert torch.allclose(rtg, torch.tensor([1.5, 1.0, 2.0]))

    run_dir = tmp_path / "tvi"
    run(ddpg_config(run_dir, "method=tvi", f"checkpoint={tvi_run}"))
    history = json.loads((run_dir / "metrics.json").read_text())["history"]
    report = diagnosis.diagnose(run_dir, episodes=2)  # the evaluation's 2 episodes, same seeds
    assert math.isclose(report["initial_actor"]["return"], history[0]["eval/reward"], rel_tol=1e-5)
    assert math.isclose(report["final_actor"]["return"], history[-1]["eval/reward"], rel_tol=1e-5)
    assert report["frames"] == 80 and report["updates"] == 20
    critic = report["final_critic_on_initial_actor"]
    assert critic["grad_norm_arm"] > 0 and -1.0 <= critic["cosine_grad_command"] <= 1.0
    assert critic["return_to_go_mean"] > 0  # shaped rewards are positive


@pytest.mark.parametrize("method", ["tvi", "flat_il"])
def test_ddpgfd_smoke_run_mixes_demos_pretrains_the_critic_and_adds_an_annealed_bc_term(
        tvi_run: Path, tmp_path: Path, method: str, capsys):
    run_dir = tmp_path / f"fd_{method}"
    run(ddpg_config(run_dir, f"method={method}", f"checkpoint={tvi_run}", "ddpgfd.demos=2",
                    "ddpgfd.critic_pretrain_updates=5", "ddpgfd.bc_weight=1.0", "ddpgfd.bc_anneal_updates=30",
                    "replay_buffer.sequence_length=4", "replay_buffer.burn_in=1",
                    f"ddpgfd.q_filter={str(method == 'flat_il').lower()}",  # the Q-filtered BC term runs too
                    "ddpgfd.q_alpha=" + ("2.5" if method == "tvi" else "null"),  # and TD3+BC's Q scale
                    "ddpgfd.anchor_weight=" + ("0.5" if method == "flat_il" else "0")))  # and the anchor
    assert "critic pretraining on demonstration returns: 5 updates" in capsys.readouterr().out
    history = json.loads((run_dir / "metrics.json").read_text())["history"]
    assert history[-1]["train/updates"] == 20
    # the BC term reached the actor loss, its weight annealed: 1 - 14 / 30 at the last (20th) update
    assert history[-1]["train/loss_bc"] >= 0.0 and abs(history[-1]["train/bc_weight"] - (1 - 14 / 30)) < 1e-6
    # the anchor to the imitation weights: > 0 once the actor has moved, logged only where it is on
    assert (history[-1].get("train/loss_anchor", 0.0) > 0) == (method == "flat_il")
    with pytest.raises(ValueError, match="demo_fraction"):
        check_config(ddpg_config(run_dir, "method=flat_rl", "ddpgfd.demo_fraction=0"))
    with pytest.raises(ValueError, match="q_alpha"):
        check_config(ddpg_config(run_dir, "method=flat_rl", "ddpgfd.q_alpha=0"))


def test_default_fine_tuning_anchors_only_imitation_and_falls_back_to_plain_ddpg_without_demos(
        tvi_run: Path, tmp_path: Path, capsys):
    """The defaults' DDPGfD (demos in the replay, critic pretraining, BC 1 -> 0, the anchor) is used where
    the run has demonstrations; the anchor holds only actors initialised from them; train=paper is off."""
    plain = tmp_path / "plain"
    run(ddpg_config(plain, "method=flat_rl"))  # no checkpoint, no data.path: nothing to replay
    assert "no demonstrations (no checkpoint, no data.path): plain DDPG" in capsys.readouterr().out
    history = json.loads((plain / "metrics.json").read_text())["history"]
    assert history[-1]["train/updates"] == 20 and "train/bc_weight" not in history[-1]
    with_demos = tmp_path / "demos"
    run(ddpg_config(with_demos, "method=flat_rl", f"checkpoint={tvi_run}"))  # the checkpoint's demos
    last = json.loads((with_demos / "metrics.json").read_text())["history"][-1]
    assert last["train/bc_weight"] > 0 and "train/loss_anchor" not in last  # a random start is not anchored
    cfg = ddpg_config(tmp_path / "x")
    assert cfg.ddpgfd.anchor_weight > 0 and cfg.ddpgfd.demos > 0 and cfg.tvi_actor.low_level == "auto"
    paper = ddpg_config(tmp_path / "x", "train=paper")
    assert (paper.ddpgfd.demos, paper.ddpgfd.bc_weight, paper.ddpgfd.anchor_weight) == (0, 0.0, 0.0)
    assert (paper.tvi_actor.low_level, paper.model.num_layers, paper.collector.total_frames) == ("plan", 8, 100000)
