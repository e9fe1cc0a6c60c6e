"""Behaviour cloning for flat_il: standardised inputs and targets, random windows, demonstration
statistics, and the env's context in the demonstrations' key order."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from tvirl.rl import FLAT_DELTA, FlatActor, JointSpaceMap, behaviour_clone, prepare_demo_batch
from tvirl.rl.bc import bc_loss, demo_statistics, random_windows

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))


class _Demos:
    """The two things :func:`demo_statistics` reads from a DemonstrationDataset."""

    def __init__(self, data: TensorDict, train: list[int]) -> None:
        self.data, self._train = data, train

    def split_ids(self, split: str) -> list[int]:
        return self._train


def toy_demos(n: int = 48, steps: int = 12, seed: int = 0) -> TensorDict:
    """[n, steps] demonstrations of a known policy in the units that broke flat_il: state
    differences ~0.01 and a context entry that varies by ~0.01 around 0.8 (an object position),
    which alone decides the second action dim."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, steps, 3, generator=g)
    context = 0.8 + 0.01 * torch.randn(n, steps, 2, generator=g)
    action = torch.stack([0.02 * obs[..., 0], 0.01 * (context[..., 0] - 0.8) / 0.01, 0.03 * obs[..., 1]], -1)
    mask = torch.ones(n, steps, dtype=torch.bool)
    return TensorDict({"observation": obs, "context": context, "action": action, ("collector", "mask"): mask,
                       "episode": torch.arange(n).unsqueeze(-1).expand(n, steps)}, [n, steps])


def flat_actor(seed: int = 0) -> FlatActor:
    torch.manual_seed(seed)
    joint_map = JointSpaceMap.identity(state_dim=3, control_freq=20, max_joint_velocity=1.0)
    return FlatActor(3, 3, joint_map, hidden_size=16, num_layers=1, context_dim=2)


def test_demo_statistics_are_per_dim_over_the_train_split_only():
    data = toy_demos(6, 5).reshape(-1)
    data["action"][data["episode"] == 5] = 100.0  # a held-out episode must not count
    mean, std = demo_statistics(_Demos(data, [0, 1, 2, 3, 4]))["action"]
    train = data["action"][data["episode"] < 5]
    assert torch.allclose(mean, train.mean(0)) and torch.allclose(std, train.std(0))


def test_flat_actor_standardises_its_inputs_and_predicts_standardised_state_differences():
    batch = toy_demos(4, 6)
    actor, plain = flat_actor(), flat_actor()  # same weights, identity statistics
    prepare_demo_batch(batch, actor)  # same weights, identity statistics
    stats = {"observation": (torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 3.0])),
             "context": (torch.tensor([0.8, 0.8]), torch.tensor([0.01, 0.01])),
             "action": (torch.tensor([0.0, 0.1, -0.1]), torch.tensor([0.02, 0.01, 0.03]))}
    actor.set_statistics(stats)
    scaled = batch.clone()
    scaled["observation"] = (batch["observation"] - stats["observation"][0]) / stats["observation"][1]
    scaled["prev_action"] = (batch["prev_action"] - stats["action"][0]) / stats["action"][1]
    scaled["context"] = (batch["context"] - stats["context"][0]) / stats["context"][1]
    with torch.no_grad():
        out = bc_loss(actor, FLAT_DELTA, batch), actor(batch.clone())[FLAT_DELTA]
        ref = plain(scaled.clone())[FLAT_DELTA]
    assert torch.allclose(out[1], stats["action"][0] + stats["action"][1] * ref, atol=1e-5)
    assert torch.equal(actor.delta_scale, stats["action"][1])


def heldout_normalised_error(actor: FlatActor, batch: TensorDict) -> torch.Tensor:
    """Per-dim mean squared error over the action variance (1 - R^2) on held-out demos."""
    with torch.no_grad():
        from torchrl.modules import set_recurrent_mode

        with set_recurrent_mode(True):
            pred = actor(prepare_demo_batch(batch.clone(), actor))[FLAT_DELTA]
    target = batch["action"]
    return ((pred - target) ** 2).mean((0, 1)) / target.var((0, 1))


def test_bc_recovers_a_known_small_scale_policy_only_when_standardised():
    train, test = toy_demos(48, 12, seed=0), toy_demos(16, 12, seed=1)
    batches = [train[i : i + 16] for i in range(0, 48, 16)]
    stats = demo_statistics(_Demos(train.reshape(-1), list(range(48))))
    fixed = flat_actor()
    fixed.set_statistics(stats)
    behaviour_clone(fixed, FLAT_DELTA, batches, updates=300, lr=1e-2, scale=stats["action"][1])
    raw = flat_actor()
    behaviour_clone(raw, FLAT_DELTA, batches, updates=300, lr=1e-2)
    fixed_err, raw_err = heldout_normalised_error(fixed, test), heldout_normalised_error(raw, test)
    assert (fixed_err < 0.1).all(), fixed_err  # every dim learnt, the context-driven one included
    assert raw_err[1] > 0.5, raw_err  # raw units: the 0.01-scale context signal is not picked up


def test_random_windows_keep_prev_action_of_the_whole_trajectory_and_start_a_sequence():
    T = 10
    action = torch.arange(2 * T, dtype=torch.float32).reshape(2, T, 1) + 1
    mask = torch.arange(T).expand(2, T) < torch.tensor([[T], [4]])
    batch = TensorDict({"observation": action.clone(), "action": action, ("collector", "mask"): mask,
                        "is_init": torch.zeros(2, T, dtype=torch.bool)}, [2, T])
    batch = prepare_demo_batch(batch, flat_actor())  # only its prev_action key is used
    g = torch.Generator().manual_seed(0)
    starts = set()
    for _ in range(30):
        w = random_windows(batch, 5, g)
        assert w.shape == (2, 5)
        first = int(w["action"][0, 0, 0]) - 1  # row 0's action at t is t + 1
        starts.add(first)
        assert w["action"][0, :, 0].tolist() == [float(first + 1 + k) for k in range(5)]
        assert float(w["prev_action"][0, 0, 0]) == float(first)  # a_{t-1} of the full trajectory (0 at t=0)
        assert w["is_init"][:, 0].all() and not w["is_init"][:, 1:].any()
        assert w["collector", "mask"][1].tolist() == [True] * 4 + [False]  # short row: from 0, padding masked
    assert starts == set(range(T - 5 + 1))  # every start is drawn


def test_env_context_is_robot_state_then_object_state_as_in_the_demonstrations():
    from hier_ddpg_utils import make_env

    from tvirl.envs import RobosuiteEnv

    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    primer = flat_actor().make_tensordict_primer()
    base = RobosuiteEnv("Lift", max_steps=5, seed=0)
    env = make_env({}, joint_map, primer, base=base)
    td = env.reset()
    assert torch.equal(td["context"], torch.cat([td["robot_state"], td["object_state"]], -1))
    env.close()


def test_gripper_deadband_holds_small_gripper_commands_and_leaves_the_arm_alone():
    from dataclasses import replace

    from tvirl.rl import DeltaToCommand

    joint_map = replace(JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0),
                        gripper_deadband=0.03)
    delta = torch.zeros(3, 8)
    delta[:, :7] = 0.0005  # a tiny arm step stays a (tiny) command
    delta[:, 7] = torch.tensor([0.002, -0.0029, 0.004])  # gripper gain 10: commands 0.02, -0.029, 0.04
    out = DeltaToCommand(joint_map, "delta")(TensorDict({"delta": delta}, [3]))["action"]
    assert torch.allclose(out[:, :7], delta[:, :7] * 20.0)
    assert out[0, 7] == 0 and out[1, 7] == 0  # below the deadband: hold (robosuite moves on any sign)
    assert torch.isclose(out[2, 7], torch.tensor(0.04))
    assert torch.equal(joint_map.delta_to_command(delta), out)


def test_flat_actor_reads_only_the_kept_context_entries():
    torch.manual_seed(0)
    joint_map = JointSpaceMap.identity(state_dim=3, control_freq=20, max_joint_velocity=1.0)
    actor = FlatActor(3, 3, joint_map, hidden_size=8, num_layers=1, context_dim=5, context_keep=[3, 4], prev_action=False)
    assert "prev_action" not in actor.in_keys
    actor.set_statistics({"context": (torch.arange(5.0), torch.full((5,), 2.0))})
    td = TensorDict({"observation": torch.randn(4, 3), "context": torch.randn(4, 5)}, [4])
    with torch.no_grad():
        base = actor(td.clone())[FLAT_DELTA]
        dropped = td.clone()
        dropped["context"][:, :3] += 10.0  # e.g. the robot state's velocities
        kept = td.clone()
        kept["context"][:, 3] += 1.0
        assert torch.equal(actor(dropped)[FLAT_DELTA], base)
        assert not torch.allclose(actor(kept)[FLAT_DELTA], base)
    assert torch.equal(actor.module[1].module[1].loc, torch.tensor([3.0, 4.0]))  # the kept entries' stats


def test_input_noise_has_the_given_per_dim_std_and_leaves_the_targets():
    from tvirl.rl.bc import add_input_noise

    batch = TensorDict({"observation": torch.zeros(200, 50, 2), "action": torch.ones(200, 50, 2)}, [200, 50])
    noisy = add_input_noise(batch, {"observation": torch.tensor([0.1, 2.0])}, torch.Generator().manual_seed(0))
    std = noisy["observation"].reshape(-1, 2).std(0)
    assert torch.allclose(std, torch.tensor([0.1, 2.0]), rtol=0.03)
    assert torch.equal(noisy["action"], batch["action"]) and not batch["observation"].any()


def test_gripper_targets_are_the_direction_of_the_last_substantial_gripper_change():
    from tvirl.rl.bc import GripperTargets

    # a Lift-like gripper: reset transient, opening, holding open, closing, holding closed
    grip = torch.tensor([1.4, 1.0, -0.2, -0.05, -0.004, -0.005, 0.3, 0.5, 0.001, -0.002])
    action = torch.zeros(1, 10, 8)
    action[0, :, 7], action[0, :, 0] = grip, 0.7
    stats = {"action": (torch.zeros(8), torch.full((8,), 0.25))}
    targets = GripperTargets.from_data(stats, torch.full((8,), 4.0), (7,), fraction=0.1)  # threshold 0.025
    out = targets(action)
    assert out[0, :, 7].tolist() == [0.25, 0.25, -0.25, -0.25, -0.25, -0.25, 0.25, 0.25, 0.25, 0.25]  # 1 / gain
    assert torch.equal(out[..., :7], action[..., :7]) and action[0, 4, 7] == -0.004  # arm kept, input untouched


def test_command_map_is_linear_to_the_knee_then_saturates_smoothly_and_inverts():
    from tvirl.rl.normalization import KNEE, soft_clip

    x = torch.tensor([-3.0, -0.95, -0.5, 0.0, 0.3, 0.9, 0.91, 1.2, 5.0], requires_grad=True)
    y = soft_clip(x)
    assert torch.equal(y[2:6], x[2:6].detach())  # identity on [-0.9, 0.9]
    assert (y.abs() <= 1).all() and y[-1] > 0.999 and y[-2] < y[-1] and y[1] > -1
    (grad,) = torch.autograd.grad(y.sum(), x)
    assert (grad[1:-1] > 0).all() and abs(float(grad[6]) - 1.0) < 0.01  # slope 1 at the knee, > 0 beyond
    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    delta = torch.linspace(-0.06, 0.06, 8).expand(2, 8) * torch.tensor([[1.0], [0.4]])
    command = joint_map.delta_to_command(delta)
    assert torch.allclose(joint_map.command_to_delta(command), delta, atol=1e-4)
    assert KNEE == 0.9


def test_expert_targets_clone_the_experts_command_not_the_realised_noisy_change():
    """DART-style demos: the executed (realised) change is the expert's command plus noise; with
    ExpertTargets the cloned actor's command matches the expert's clean command (a function of the
    state), with the realised targets it cannot (the noise is not predictable)."""
    from tvirl.rl import ExpertTargets

    gain = JointSpaceMap.identity(state_dim=3, control_freq=20, max_joint_velocity=1.0).gain  # the actor's

    def demos(seed):
        batch = toy_demos(48, 12, seed)
        command = 0.5 * (0.5 * batch["observation"][..., :3]).tanh()  # the expert: a function of the state
        noise = 0.3 * torch.randn(command.shape, generator=torch.Generator().manual_seed(seed + 1))
        batch["expert", "action"] = command
        batch["action"] = (command + noise) / gain  # the realised change: the noisy command's
        return batch

    train, test = demos(0), demos(1)
    errors = {}
    for name, targets in (("expert", ExpertTargets(gain)), ("realised", None)):
        actor = flat_actor()
        data = _Demos(train.reshape(-1), list(range(48)))
        stats = demo_statistics(data, targets=targets)
        actor.set_statistics(stats)
        behaviour_clone(actor, FLAT_DELTA, [train[i : i + 16] for i in range(0, 48, 16)], updates=300, lr=3e-3,
                        scale=stats["action"][1], targets=targets)
        with torch.no_grad():
            from torchrl.modules import set_recurrent_mode

            with set_recurrent_mode(True):
                out = actor(prepare_demo_batch(test.clone(), actor))["action"]
        errors[name] = float((out - test["expert", "action"]).abs().mean())
    assert errors["expert"] < 0.06 and errors["expert"] < 0.4 * errors["realised"], errors  # 0.037, 0.140 measured
    stats = demo_statistics(_Demos(train.reshape(-1), list(range(48))), targets=ExpertTargets(2 * gain))
    assert torch.allclose(stats["action"][0], (train["expert", "action"] / (2 * gain)).reshape(-1, 3).mean(0), atol=1e-6)
    import pytest

    with pytest.raises(KeyError, match="expert"):
        ExpertTargets(gain)(toy_demos(2, 3))
    with pytest.raises(ValueError, match="not both"):
        behaviour_clone(flat_actor(), FLAT_DELTA, [train], updates=1, lr=1e-3, targets=ExpertTargets(gain),
                        gripper=object())


def test_memoryless_flat_actor_ignores_its_history():
    """flat_actor.memoryless: the output at t depends on the inputs at t only."""
    torch.manual_seed(0)
    joint_map = JointSpaceMap.identity(state_dim=3, control_freq=20, max_joint_velocity=1.0)
    actor = FlatActor(3, 3, joint_map, hidden_size=16, num_layers=2, context_dim=2, prev_action=False,
                      memoryless=True)
    batch = prepare_demo_batch(toy_demos(2, 6), actor)
    changed = batch.clone()
    changed["observation"][:, :3] += 1.0  # different history, same last three steps
    from torchrl.modules import set_recurrent_mode

    with torch.no_grad(), set_recurrent_mode(True):
        a, b = actor(batch.clone())[FLAT_DELTA], actor(changed)[FLAT_DELTA]
    assert torch.allclose(a[:, 3:], b[:, 3:], atol=1e-6) and not torch.allclose(a[:, :3], b[:, :3])


def test_cosine_schedule_decays_the_steps_to_zero_over_the_updates():
    """bc.lr_schedule=cosine: Adam's steps shrink with the rate, from lr at the first update to ~0 at
    the last (a constant rate keeps stepping), so the weights kept are not one step of a noisy walk."""
    import pytest

    train = toy_demos(48, 12, 0)
    stats = demo_statistics(_Demos(train.reshape(-1), list(range(48))))
    steps = {}
    for schedule in ("constant", "cosine"):
        actor = flat_actor()
        actor.set_statistics(stats)
        snapshots = []

        def batches():  # a snapshot of the weights before every update (the one after the last: below)
            for i in range(40):
                snapshots.append(torch.cat([p.detach().flatten() for p in actor.parameters()]))
                yield train[(8 * i) % 48 : (8 * i) % 48 + 8]

        behaviour_clone(actor, FLAT_DELTA, batches(), updates=40, lr=1e-2, scale=stats["action"][1],
                        lr_schedule=schedule)
        snapshots.append(torch.cat([p.detach().flatten() for p in actor.parameters()]))
        norms = torch.stack([(b - a).norm() for a, b in zip(snapshots[:-1], snapshots[1:])])  # one per update
        steps[schedule] = (float(norms[0]), float(norms[19]), float(norms[-1]))
    constant, cosine = steps["constant"], steps["cosine"]
    assert cosine[0] == pytest.approx(constant[0], rel=1e-4), steps  # the same first step at lr
    assert 0.3 < cosine[1] / cosine[0] < 0.8, steps  # about half the rate halfway
    assert cosine[2] < 0.02 * cosine[0] and constant[2] > 0.2 * constant[0], steps
    with pytest.raises(ValueError, match="lr_schedule"):
        behaviour_clone(flat_actor(), FLAT_DELTA, [train], updates=1, lr=1e-3, lr_schedule="linear")
