"""Option goals (tvirl.rl.OptionGoals): which context entries an option drives to a goal, the plan
correction that meets it, and the closed loop through the tracker, on a redundant linear arm."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from tvirl.rl.option_goals import OptionGoals
from tvirl.rl.segmental_actor import OptionTracker, tracking_gains

ARM, REACH, LIFT = 7, 10, 10  # 7 joints (+ 1 gripper dim), the two options' lengths
OFFSET = torch.tensor([0.0, 0.0, 0.02])  # where the reach ends relative to the object


def arm(seed: int = 0) -> torch.Tensor:
    """A redundant linear arm: eef = M q, M [3, 7]."""
    return torch.randn(3, ARM, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 0.3


def context(m: torch.Tensor, q: torch.Tensor, obj: torch.Tensor) -> torch.Tensor:
    """[eef (3), object (3), object − eef (3)], as a task context holds them."""
    eef = q[..., :ARM] @ m.T
    return torch.cat([eef, obj.expand_as(eef), obj - eef], -1)


def demos(m: torch.Tensor, n: int = 40, seed: int = 1) -> tuple[torch.Tensor, ...]:
    """A reach to the object with the gripper open (ending at OFFSET from it, via a random null-space
    posture: the joint state where it ends is not a function of the object), then a lift of 0.1 in z
    with the gripper closed."""
    g = torch.Generator().manual_seed(seed)
    pinv = torch.linalg.pinv(m)
    null = torch.eye(ARM, dtype=m.dtype) - pinv @ m
    obs, ctx = [], []
    for _ in range(n):
        obj = torch.rand(3, generator=g, dtype=m.dtype) * 0.1 - 0.05
        q0 = torch.randn(ARM, generator=g, dtype=m.dtype) * 0.01
        noise = torch.randn(3, generator=g, dtype=m.dtype) * 1e-3
        q1 = q0 + pinv @ (obj + OFFSET + noise - m @ q0) + null @ torch.randn(ARM, generator=g, dtype=m.dtype) * 0.3
        q2 = q1 + pinv @ torch.tensor([0.0, 0.0, 0.1], dtype=m.dtype)
        phase = torch.linspace(0, 1, REACH + 1, dtype=m.dtype)[:, None]
        qs = torch.cat([q0 + phase * (q1 - q0), (q1 + phase * (q2 - q1))[1:]])
        gripper = torch.where(torch.arange(len(qs)) < REACH, -1.0, 1.0).to(m.dtype)[:, None]  # open, then closed
        obs.append(torch.cat([qs, gripper], -1))
        ctx.append(context(m, qs, obj))
    obs, ctx = torch.stack(obs), torch.stack(ctx)
    starts = torch.zeros(obs.shape[:2], dtype=torch.bool)
    starts[:, [0, REACH]] = True
    return obs, ctx, starts, torch.ones(obs.shape[:2])


@pytest.fixture(scope="module")
def fitted() -> tuple[torch.Tensor, OptionGoals, tuple]:
    m = arm()
    data = demos(m)
    return m, OptionGoals.fit(*data, neighbours=8), data


def test_the_reach_is_weighted_on_the_object_offset_and_the_object_which_the_arm_cannot_move_not_at_all(fitted):
    _, goals, (obs, *_rest) = fitted
    reach, lift = goals.match(obs[:, 0].float()), goals.match(obs[:, REACH].float())
    assert torch.equal(reach, torch.arange(0, 2 * len(obs), 2)) and torch.equal(lift, reach + 1)  # each its own
    w = goals.weight[reach]
    assert (w[:, 3:6] == 0).all()  # the object: the arm does not move it
    ratio = w[:, 6:].amin(-1) / w[:, :3].amax(-1)  # the offset, not where the arm is in the world
    assert ratio.median() > 100 and ratio.min() > 5
    assert (goals.goal[reach, 6:] + OFFSET).abs().max() < 3e-3  # object − eef = −OFFSET (demo noise 1e-3)
    assert (goals.goal[lift, 6:] + OFFSET + torch.tensor([0.0, 0.0, 0.1])).abs().max() < 3e-3


def test_the_correction_moves_a_plan_that_ignores_the_object_onto_it(fitted):
    m, goals, (obs, *_rest) = fitted
    pinv = torch.linalg.pinv(m)
    obj = torch.tensor([0.04, -0.03, 0.01], dtype=m.dtype)
    q0 = obs[0, 0]
    end = q0.clone()
    end[:ARM] += pinv @ (OFFSET - m @ q0[:ARM])  # the average reach: to an object at the origin
    shift = goals.correction(q0[None].float(), q0[None].float(), context(m, q0, obj)[None].float(), end[None].float())
    assert (shift[0, ARM:] == 0).all()  # the gripper is left to the plan
    miss_before = (m @ end[:ARM] - obj) - OFFSET
    miss_after = (m @ (end + shift[0].double())[:ARM] - obj) - OFFSET
    assert miss_before.norm() > 0.04 and miss_after.norm() < 2e-3


class AverageReach(nn.Module):
    """A decoder that plans every option as the reach to an object at the origin, whatever z."""

    horizon, action_dim = REACH, ARM + 1

    def __init__(self, m: torch.Tensor) -> None:
        super().__init__()
        self.m, self.pinv = m.float(), torch.linalg.pinv(m).float()

    def forward(self, z: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        step = torch.zeros_like(start)  # the gripper (open) stays
        step[..., :ARM] = (OFFSET.float() - start[..., :ARM] @ self.m.T) @ self.pinv.T / REACH
        return step.unsqueeze(-2).expand(*start.shape[:-1], REACH, start.shape[-1])


@pytest.mark.parametrize("lag", [0.0, 0.3])
def test_tracking_with_goals_ends_the_reach_at_the_object_closed_loop(fitted, lag: float):
    m, goals, (obs, *_rest) = fitted
    obj = torch.tensor([[0.04, -0.03, 0.01], [-0.05, 0.02, 0.0]], dtype=m.dtype)
    ends = {}
    for name, with_goals in (("plan", None), ("goals", goals)):
        tracker = OptionTracker(AverageReach(m), tracking_gains(ARM + 1, 1.0, 0.0), goals=with_goals)
        s = obs[:2, 0].float()
        plan = torch.zeros(2, REACH + 1, ARM + 1)
        for t in range(REACH):
            start = torch.full((2,), t == 0)
            steps = torch.full((2,), t)
            delta, _, plan = tracker.step(s, start, torch.zeros(2, 1), steps, plan,
                                          context=context(m, s.double(), obj).float())
            s = s + (1 - lag) * delta  # an env that realises only part of each command
        ends[name] = ((s[:, :ARM].double() @ m.T - obj) - OFFSET).norm(dim=-1)
    assert (ends["plan"] > 0.03).all()
    limit = 2e-3 if lag == 0 else 0.01
    assert (ends["goals"] < limit).all(), ends
