"""RobosuiteEnv: specs, truncation, seeding, action scaling, bad input; experts' phase labels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from tvirl.envs import (
    SKILL_IDS,
    SKILLS,
    TASK_IDS,
    RobosuiteEnv,
    WaypointExpert,
    run_episode,
)


@pytest.fixture(scope="module")
def lift_env():
    env = RobosuiteEnv("Lift", max_steps=200, seed=0)
    yield env
    env.close()


def _constant(env, action, steps):
    td = env.reset()
    out = []
    for _ in range(steps):
        td = env.step(td.set("action", action))["next"]
        out.append(td.clone())
    return torch.stack(out)


def test_specs_and_keys(lift_env):
    check_env_specs(lift_env)
    td = lift_env.reset()
    assert td["observation"].shape == (8,)
    assert td["robot_state"].shape == (50,)
    assert td["object_state"].shape == (10,)
    assert td["task"].dtype == torch.int64 and int(td["task"]) == TASK_IDS["Lift"]
    assert td["success"].dtype == torch.bool and not td["success"].item()
    assert lift_env.action_spec.shape == (8,)
    assert float(lift_env.action_spec.space.low.min()) == -1.0
    assert float(lift_env.action_spec.space.high.max()) == 1.0
    # gripper starts open: -1 is fully open, the arm value is the 7 joint positions
    assert -1.05 < float(td["observation"][7]) < 0.0
    np.testing.assert_allclose(td["observation"][:7].numpy(), lift_env.suite_env.robots[0]._joint_positions, atol=1e-6)


@pytest.fixture(scope="module")
def can_env():
    env = RobosuiteEnv("PickPlaceCan", max_steps=400, seed=0)
    yield env
    env.close()


def test_reset_observation_is_complete(can_env):
    can_env.set_seed(0)
    state = can_env.reset()["object_state"]
    # Can_to_robot0_eef_pos, _quat, Can_pos, Can_quat: robosuite's own reset leaves the first 7 at 0
    assert state.shape == (14,) and bool((state[:3] != 0).all()) and float(state[3:7].norm()) > 0.99


def test_timeout_is_truncated_not_terminated(lift_env):
    lift_env.max_steps = 6
    try:
        roll = lift_env.rollout(20, break_when_any_done=True)
    finally:
        lift_env.max_steps = 200
    assert roll.shape == (6,)
    assert roll["next", "truncated"].squeeze(-1).tolist() == [False] * 5 + [True]
    assert not roll["next", "terminated"].any()
    assert torch.equal(roll["next", "done"], roll["next", "truncated"])


def test_terminate_on_success_sets_terminated():
    env = RobosuiteEnv("Lift", max_steps=150, terminate_on_success=True)
    expert = WaypointExpert(env)
    env.set_seed(1)
    roll = env.rollout(150, policy=expert, break_when_any_done=True)
    env.close()
    assert roll["next", "terminated"][-1].item() and roll["next", "success"][-1].item()
    assert not roll["next", "truncated"].any()
    assert roll.shape[0] < 150


def test_set_seed_reproducible(lift_env):
    action = torch.full((8,), 0.3)
    first = []
    for seed in (7, 7, 8):
        lift_env.set_seed(seed)
        td = lift_env.reset()
        td = lift_env.step(td.set("action", action))["next"]
        first.append((td["object_state"].clone(), td["observation"].clone()))
    assert torch.equal(first[0][0], first[1][0]) and torch.equal(first[0][1], first[1][1])
    assert not torch.allclose(first[0][0][:3], first[2][0][:3])  # cube placed elsewhere
    # another instance (e.g. in a worker process) builds the same model: same seed, same episode
    other = RobosuiteEnv("Lift", seed=7)
    td = other.reset()
    td = other.step(td.set("action", action))["next"]
    other.close()
    assert torch.equal(td["object_state"], first[0][0]) and torch.equal(td["observation"], first[0][1])


def test_constant_action_moves_joints_at_commanded_rate(lift_env):
    command = np.array([0.5, -0.3, 0.4, 0.2, -0.5, 0.3, 0.6])
    steps = _constant(lift_env, torch.tensor(np.append(command, -1.0), dtype=torch.float32), 30)
    q = steps["observation"][:, :7].numpy()
    rate = (q[-1] - q[9]) / (20 * lift_env.dt)  # after a short transient
    np.testing.assert_allclose(rate, command * lift_env.max_joint_velocity, rtol=0.05, atol=0.01)
    # out-of-range commands are clipped to the [-1, 1] box
    fast = _constant(lift_env, torch.tensor([3.0] + [0.0] * 6 + [-1.0]), 30)["observation"][:, 0]
    assert abs(float(fast[-1] - fast[9]) / (20 * lift_env.dt) - lift_env.max_joint_velocity) < 0.05


@pytest.mark.parametrize(
    "kwargs, match",
    [({"task": "Stack"}, "unknown task 'Stack'"), ({"task": "Lift", "robot": "Panda"}, "robot 'Panda'")],
)
def test_unknown_task_or_robot(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RobosuiteEnv(**kwargs)


@pytest.mark.parametrize(
    "action, match",
    [(torch.zeros(7), r"shape \(7,\); expected \(8,\)"),
     (torch.tensor([0.0, float("nan")] + [0.0] * 6), "non-finite value at index 1")],
)
def test_bad_actions(lift_env, action, match):
    td = lift_env.reset()
    with pytest.raises(ValueError, match=match):
        lift_env.step(td.set("action", action))


def _check_phases(skill_id: np.ndarray, expected: list[str]) -> None:
    ids = [SKILL_IDS[s] for s in expected]
    changes = np.flatnonzero(np.diff(skill_id) != 0) + 1
    segments = np.split(skill_id, changes)
    assert [int(s[0]) for s in segments] == ids  # each phase once, non-empty, in order
    assert all(len(s) > 0 and (s == s[0]).all() for s in segments)
    assert len(changes) == len(ids) - 1  # boundaries exactly where the phase changes


def test_lift_expert_succeeds_with_ordered_phases(lift_env):
    expert = WaypointExpert(lift_env)
    for seed in (0, 1):
        ep = run_episode(lift_env, expert, seed)
        assert ep.success, f"Lift expert failed on seed {seed}"
        _check_phases(ep.skill_id, ["reach", "descend", "grasp", "lift"])
        assert ep.obs["joint_pos"].shape == (ep.num_steps + 1, 7)
        assert np.abs(ep.actions).max() <= 1.0


def test_pick_place_can_expert_uses_all_phases(can_env):
    ep = run_episode(can_env, WaypointExpert(can_env), seed=0)
    assert ep.success
    _check_phases(ep.skill_id, list(SKILLS))


def test_offscreen_frames_to_gif(tmp_path):
    try:
        env = RobosuiteEnv("Lift", offscreen=True, image_size=32)
        env.reset()
        frame = env.render_frame()
    except Exception as err:  # noqa: BLE001 (no EGL/OSMesa on this machine: any GL error)
        pytest.skip(f"offscreen rendering unavailable: {err}")
    from tvirl.envs.video import save_gif

    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.step(env.reset().set("action", torch.tensor([1.0] * 7 + [1.0])))
    path = save_gif([frame, env.render_frame()], tmp_path / "clip.gif")
    env.close()
    assert path.stat().st_size > 0


def test_frames_need_offscreen_renderer(lift_env):
    with pytest.raises(RuntimeError, match="offscreen=True"):
        lift_env.render_frame()


def test_expert_aborts_when_the_object_is_lost(can_env):
    expert = WaypointExpert(can_env)
    can_env.set_seed(0)
    td = can_env.reset()
    while expert.phase < SKILL_IDS["transport"]:
        td = step_mdp(can_env.step(expert(td)))
    assert not expert.done and not expert.aborted
    sim = can_env.suite_env.sim
    joint = sim.model.get_joint_qpos_addr("Can_joint0")
    sim.data.qpos[joint[0] : joint[0] + 3] += [0.0, 0.0, -0.3]  # the can falls out of the grasp
    sim.forward()
    expert(td)
    assert expert.done and expert.aborted
    assert torch.equal(td["action"][:7], torch.zeros(7))  # holds still instead of chasing it
