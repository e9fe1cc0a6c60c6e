"""η's option codes replaced by the nearest demonstrated option's: a nonparametric high level.

On PickPlaceCan π plays q's own options of held-out demos well (7 of 10 succeed through the
planned-termination loop, ``benchmarks/tvi_actor.py --oracle-demos``), while η's codes at q's option
starts miss q's by 0.6 of the codes' spread (teacher-forced) and η → π succeeds in about one
episode in ten. :class:`NearestCodes` asks whether the situation holds the code even where η does
not learn it: at every option start it takes q's MAP code of the training option that started in
the most similar situation. Among the training options whose start states are within
``POOL_RADIUS`` × the distance to the k-th nearest (the state says which kind of option is due: a
reach, a lift), it takes the one whose start context is nearest (where the object is); both are
standardised by the demonstrations' statistics.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from tvirl.data.contract import MASK
from tvirl.modules import keys as K
from tvirl.modules.segmental import SegmentalPosterior
from tvirl.rl.demo_options import demo_map_options

POOL_RADIUS = 2.0  # the pool: every option within this × the k-th nearest start state


class NearestCodes(TensorDictModuleBase):
    """Where an option starts (``option_b``), ``option_z`` becomes the code of the nearest training
    option (see the module doc); elsewhere z is left as it is. Build with :meth:`fit` or
    :meth:`from_demonstrations`."""

    def __init__(self, starts: torch.Tensor, contexts: torch.Tensor, codes: torch.Tensor, *, neighbours: int,
                 state_loc: torch.Tensor, state_scale: torch.Tensor, context_loc: torch.Tensor,
                 context_scale: torch.Tensor, observation_key: NestedKey = K.OBSERVATION,
                 context_key: NestedKey = K.CONTEXT, option_b_key: NestedKey = K.OPTION_B,
                 option_z_key: NestedKey = K.OPTION_Z) -> None:
        super().__init__()
        for name, value in (("starts", starts), ("contexts", contexts), ("codes", codes), ("state_loc", state_loc),
                            ("state_scale", state_scale), ("context_loc", context_loc),
                            ("context_scale", context_scale)):
            self.register_buffer(name, value)
        self.neighbours = int(neighbours)
        self.in_keys = [observation_key, context_key, option_b_key, option_z_key]
        self.out_keys = [option_z_key]

    @classmethod
    def fit(cls, observation: torch.Tensor, context: torch.Tensor, starts: torch.Tensor, codes: torch.Tensor,
            mask: torch.Tensor, *, neighbours: int, **keys: NestedKey) -> NearestCodes:
        """From demos ``observation [N, T, D]``, ``context [N, T, C]``, option starts ``starts [N, T]``
        (bool), the codes held within each option ``codes [N, T, Z]`` and ``mask [N, T]``."""
        at = starts.bool() & mask.bool()
        if int(at.sum()) < neighbours:
            raise ValueError(f"NearestCodes: {int(at.sum())} options in the demonstrations, fewer than {neighbours}")
        s, c = observation[at].float(), context[at].float()
        s_loc, s_scale = s.mean(0), s.std(0).clamp_min(1e-6)
        c_loc, c_scale = c.mean(0), c.std(0).clamp_min(1e-6)
        dtype = torch.get_default_dtype()
        return cls(((s - s_loc) / s_scale).to(dtype), ((c - c_loc) / c_scale).to(dtype), codes[at].to(dtype),
                   neighbours=neighbours, state_loc=s_loc.to(dtype), state_scale=s_scale.to(dtype),
                   context_loc=c_loc.to(dtype), context_scale=c_scale.to(dtype), **keys)

    @classmethod
    def from_demonstrations(cls, posterior: SegmentalPosterior, dataset, *, split: str = "train",
                            **keys: NestedKey) -> NearestCodes:
        """:meth:`fit` on q's MAP options (their mean codes) of the ``split`` demos; the pool: a tenth
        of the demos (≥ 2)."""
        batch = demo_map_options(posterior, dataset, split, needs="NearestCodes")
        return cls.fit(batch.get(K.OBSERVATION), batch.get(K.CONTEXT), batch.get(posterior.option_b_key),
                       batch.get(posterior.option_z_key), batch.get(MASK),
                       neighbours=max(2, round(batch.shape[0] / 10)), **keys)

    def match(self, state: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The training option ``[B]`` nearest each situation (``state [B, D]``, ``context [B, C]``)."""
        by_state = torch.cdist((state - self.state_loc) / self.state_scale, self.starts)
        by_context = torch.cdist((context - self.context_loc) / self.context_scale, self.contexts)
        radius = by_state.topk(min(self.neighbours, by_state.shape[-1]), largest=False).values[..., -1:]
        return by_context.masked_fill(by_state > POOL_RADIUS * radius, float("inf")).argmin(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, context, b, z = (tensordict.get(k) for k in self.in_keys)
        start = b.bool().reshape(z.shape[:-1])
        if bool(start.any()):
            nearest = self.codes[self.match(state[start], context[start])].to(z)
            z = z.clone()
            z[start] = nearest
        tensordict.set(self.out_keys[0], z)
        return tensordict
