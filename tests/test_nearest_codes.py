"""NearestCodes (tvirl.rl): η's code at an option start replaced by the code of the demonstrated option
that started in the most similar situation, told apart by the start state first, then the context."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tvirl.rl import NearestCodes


def demos(n: int = 30, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Every demo starts from one pose (state 0) with the object at a random place (the context); its
    first option's code is the object's place, its second option (from state 5) a fixed code."""
    g = torch.Generator().manual_seed(seed)
    obj = torch.rand(n, 2, generator=g)
    obs = torch.zeros(n, 10, 3)
    obs[:, 5:] = 5.0
    obs += 1e-3 * torch.randn(obs.shape, generator=g)
    ctx = obj[:, None].expand(n, 10, 2).clone()
    starts = torch.zeros(n, 10, dtype=torch.bool)
    starts[:, [0, 5]] = True
    codes = torch.cat([obj[:, None].expand(n, 5, 2), torch.full((n, 5, 2), -1.0)], 1)
    return obs, ctx, starts, codes, torch.ones(n, 10)


def test_from_one_start_pose_the_nearest_object_gives_the_code_and_the_state_gives_the_kind():
    obs, ctx, starts, codes, mask = demos()
    nearest = NearestCodes.fit(obs, ctx, starts, codes, mask, neighbours=3)
    first = nearest.match(obs[:, 0], ctx[:, 0])
    assert torch.equal(nearest.codes[first], codes[:, 0])  # each demo's own first option (its object)
    place = torch.tensor([[0.31, 0.72]])  # a new object: the code of the demo whose object is nearest
    expect = codes[(ctx[:, 0] - place).norm(dim=-1).argmin(), 0]
    assert torch.equal(nearest.codes[nearest.match(torch.zeros(1, 3), place)][0], expect)
    second = nearest.match(obs[:, 5], ctx[:, 5])  # same contexts, the other kind of start state
    assert (nearest.codes[second] == -1).all()


def test_only_option_starts_take_the_nearest_code():
    obs, ctx, starts, codes, mask = demos()
    nearest = NearestCodes.fit(obs, ctx, starts, codes, mask, neighbours=3)
    td = TensorDict({"observation": obs[:4, 0], "context": ctx[:4, 0],
                     ("option", "b"): torch.tensor([True, False, True, False]),
                     ("option", "z"): torch.full((4, 2), 9.0)}, [4])
    out = nearest(td).get(("option", "z"))
    assert torch.equal(out[[0, 2]], codes[[0, 2], 0]) and (out[[1, 3]] == 9.0).all()


def test_too_few_options_is_a_clear_error():
    obs, ctx, starts, codes, mask = demos(n=1)
    with pytest.raises(ValueError, match="fewer than 3"):
        NearestCodes.fit(obs, ctx, starts, codes, mask, neighbours=3)
