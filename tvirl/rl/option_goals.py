"""Options that end where the demonstrations' options end, in the context's frame, closed loop.

η's codes are joint-space paths from the option's start state. On Lift the joint state where the
scripted expert's reach ends is not a function of the cube's pose (a ridge map from s_0 and the
context has a held-out error of 0.25–1.04 of the spread per joint, median 0.89,
``benchmarks/phase_endpoints.py``: the arm is redundant and the state it ends in depends on the
path), yet the gripper-to-cube offset there varies by 0.1–0.2 cm across demos. So a cloned code
sends the arm a few cm from the object, and no joint-space target can be precise about it; the
demonstrations agree on where an option ends *relative to the object*.

:class:`OptionGoals` learns that from q's MAP options of the demonstrations. Per training option i,
from its neighbours N(i) (the options whose start states are nearest, standardised):

- a local linear model of how the arm moves the context, Δc ≈ Δs_arm · G, fitted on N(i)'s steps;
  the context entries it explains (R² ≥ ``min_r2``) are the ones the arm can correct;
- the goal: N(i)'s median end context, with each entry's spread (median absolute deviation, plus
  the linear model's own error over an option), so a few options of another kind in N(i) do not
  move it;
- the joint-space prior: how far N(i)'s end states spread (the plan is uncertain by that much); the
  correction is also clipped to a few times that spread, so a state the demos never visited cannot
  make it run away.

At run time (:meth:`OptionGoals.correction`) the option in force is matched to the training option
whose start is nearest its plan's start, and the plan's end is moved by the Δq that maximises
N(goal, spread²) of the predicted end context c_t + (p_L + Δq − s_t) · G under N(0, prior²) on Δq:
a weighted, damped least squares in which the entries the demonstrations agree on (the gripper
relative to the object) dominate and those they do not (where the arm is in the world) hardly
count. The predicted end starts from the *observed* context every step, so the correction closes
the loop on the object. Nothing is fitted to a task: entries, weights and scales come from the
demonstrations.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.data.contract import MASK
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.modules import keys as K
from tvirl.modules.segmental import SegmentalPosterior
from tvirl.rl.normalization import ARM_DOF

MAD_TO_STD = 1.4826  # a Gaussian's std per median absolute deviation


def _spread(values: torch.Tensor) -> torch.Tensor:
    """Robust std per column (scaled median absolute deviation)."""
    return MAD_TO_STD * (values - values.median(0).values).abs().median(0).values


class OptionGoals(nn.Module):
    """Per training option: start state, goal, the goal's weights 1/spread², the local sensitivity G,
    the correction's gain (G W Gᵀ + prior⁻²)⁻¹ G W and its per-joint limit.

    Build with :meth:`fit` (arrays) or :meth:`from_demonstrations` (q's MAP options of a dataset).
    States are in the dataset's (normalised) units, the context raw; only the first ``arm_dims``
    state dims are corrected (the gripper is commanded by the plan's direction).
    """

    def __init__(self, starts: torch.Tensor, goal: torch.Tensor, weight: torch.Tensor, sensitivity: torch.Tensor,
                 gain: torch.Tensor, limit: torch.Tensor, start_loc: torch.Tensor, start_scale: torch.Tensor) -> None:
        super().__init__()
        for name, value in (("starts", starts), ("goal", goal), ("weight", weight), ("sensitivity", sensitivity),
                            ("gain", gain), ("limit", limit), ("start_loc", start_loc), ("start_scale", start_scale)):
            self.register_buffer(name, value)

    @property
    def arm_dims(self) -> int:
        return self.sensitivity.shape[-2]

    @classmethod
    def fit(cls, observation: torch.Tensor, context: torch.Tensor, starts: torch.Tensor, mask: torch.Tensor, *,
            neighbours: int, min_r2: float = 0.9, fallback: float = 0.05, trust: float = 3.0,
            arm_dims: int = ARM_DOF) -> OptionGoals:
        """From demos ``observation [N, T, D]``, ``context [N, T, C]``, option starts ``starts [N, T]``
        (bool) and ``mask [N, T]``: each option runs from its start to the next one's (or the demo's
        last state). ``fallback``: joint directions that N(i)'s steps excite less than this fraction
        of their mean excitation take the sensitivity fitted on all steps (a descent that only moves
        down says nothing about sideways motion); ``trust``: the correction is clipped per joint to
        this many times N(i)'s end-state spread."""
        if neighbours < 2:
            raise ValueError(f"OptionGoals needs neighbours >= 2, got {neighbours}")
        obs, ctx = observation.double(), context.double()
        first, last, c1, moves, changes, owner = [], [], [], [], [], []
        for n in range(obs.shape[0]):
            length = int(mask[n].sum())
            begin = [int(t) for t in starts[n, :length].nonzero().flatten()] or [0]
            for a, b in zip(begin, begin[1:] + [length - 1]):
                if b <= a:
                    continue
                first.append(obs[n, a]), last.append(obs[n, b, :arm_dims]), c1.append(ctx[n, b])
                moves.append(obs[n, a + 1 : b + 1, :arm_dims] - obs[n, a:b, :arm_dims])
                changes.append(ctx[n, a + 1 : b + 1] - ctx[n, a:b])
                owner.append(torch.full((b - a,), len(first) - 1))
        if len(first) < neighbours:
            raise ValueError(f"OptionGoals: {len(first)} options in the demonstrations, fewer than {neighbours} neighbours")
        first, last, c1 = torch.stack(first), torch.stack(last), torch.stack(c1)
        moves, changes, owner = torch.cat(moves), torch.cat(changes), torch.cat(owner)
        loc, scale = first.mean(0), first.std(0).clamp_min(1e-6)
        near = torch.cdist((first - loc) / scale, (first - loc) / scale).topk(neighbours, largest=False).indices
        floor = 1e-3 * ctx[mask.bool()].std(0).clamp_min(1e-9)    # no entry is known better than this
        joint_floor = 1e-3 * last.std(0).clamp_min(1e-9)
        overall = torch.linalg.lstsq(moves, changes).solution                              # one G for all steps
        goals, weights, sens, gains, limits = [], [], [], [], []
        for group in near:
            steps = torch.isin(owner, group)
            x, y = moves[steps], changes[steps]
            gram = x.T @ x
            ridge = fallback * gram.diagonal().mean() * torch.eye(arm_dims, dtype=x.dtype)
            g = torch.linalg.solve(gram + ridge, x.T @ y + ridge @ overall)               # [A, C]
            residual, total = (y - x @ g).pow(2).sum(0), y.pow(2).sum(0)
            r2 = torch.where(total > 0, 1 - residual / total.clamp_min(1e-30), torch.zeros_like(total))
            per_option = residual / len(group)                                            # model error over an option
            spread2 = _spread(c1[group]).pow(2) + per_option + floor.pow(2)
            w = (r2 >= min_r2) / spread2
            joint_spread = _spread(last[group]) + joint_floor
            gains.append(torch.linalg.solve((g * w) @ g.T + torch.diag(joint_spread.pow(-2)), g * w))  # [A, C]
            goals.append(c1[group].median(0).values), weights.append(w), sens.append(g)
            limits.append(trust * joint_spread)
        dtype = torch.get_default_dtype()
        tensors = (torch.stack(v).to(dtype) for v in (goals, weights, sens, gains, limits))
        return cls(((first - loc) / scale).to(dtype), *tensors, loc.to(dtype), scale.to(dtype))

    @classmethod
    def from_demonstrations(cls, posterior: SegmentalPosterior, dataset, *, split: str = "train",
                            context_key: str = K.CONTEXT, **kwargs) -> OptionGoals:
        """:meth:`fit` on q's MAP options of the ``split`` demos; neighbours: a tenth of them (≥ 2)."""
        batch = next(iter(TrajectoryBatcher(dataset, split, 100_000, None, shuffle=False)))
        if context_key not in batch.keys():
            raise ValueError(f"OptionGoals needs the demos' task context ('{context_key}'); the dataset has none")
        if posterior.action_key not in batch.keys(True):  # q rebuilt for the env reads π's state difference key
            batch.set(posterior.action_key, batch.get(K.ACTION))
        posterior.eval()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            posterior(batch)
        kwargs.setdefault("neighbours", max(2, round(batch.shape[0] / 10)))
        return cls.fit(batch.get(K.OBSERVATION), batch.get(context_key), batch.get(posterior.option_b_key).bool(),
                       batch.get(MASK), **kwargs)

    def match(self, start: torch.Tensor) -> torch.Tensor:
        """The training option ``[B]`` whose start state is nearest each of ``start [B, D]``."""
        return torch.cdist((start - self.start_loc) / self.start_scale, self.starts).argmin(-1)

    def correction(self, start: torch.Tensor, state: torch.Tensor, context: torch.Tensor,
                   end: torch.Tensor) -> torch.Tensor:
        """The arm's end-of-plan shift ``[B, D]`` (zero past ``arm_dims``) for plans from ``start`` ending
        at ``end``, observed at ``state`` with ``context`` (see the module doc)."""
        i = self.match(start)
        remaining = (end - state)[..., : self.arm_dims]
        predicted = context + torch.einsum("ba,bac->bc", remaining, self.sensitivity[i])
        shift = torch.einsum("bac,bc->ba", self.gain[i], self.goal[i] - predicted)
        shift = shift.clamp(-self.limit[i], self.limit[i])
        return torch.cat([shift, torch.zeros_like(state[..., self.arm_dims :])], -1)
