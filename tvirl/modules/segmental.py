"""The segmental TVI model: a span encoder q(z | segment), a decoder π that must use z, and
the exact posterior over option boundaries.

Every candidate option (start ``i``, length ``L`` in the allowed range) gets its own code
``z ~ q(z | τ, i, L)`` from a span encoder over the bi-LSTM features of the whole trajectory, and
its own score, the option's ELBO::

    score(i, L) = Σ_{k<L} log π(a_{i+k} | s_i, k, z) − β KL(q(z | i, L) ‖ N(0, I)) + log p(L) − c

π draws an option from its start state, its phase and z alone (:class:`SegmentDecoder`), so
nothing but z carries the motion, and no state passes from one option into the next.
:class:`SegmentalPosterior` turns the scores into the exact posterior over segmentations
(:mod:`tvirl.modules.semi_markov`): its marginals are q's termination probabilities and its
Viterbi path the MAP options used for evaluation, behaviour cloning of η and rollouts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.modules import keys as K
from tvirl.modules._common import action_units, external_in_keys
from tvirl.modules.config import TVIModelConfig
from tvirl.modules.options import hold
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.primitives import PrimitiveMixture
from tvirl.modules.recurrent import BidirectionalEncoder
from tvirl.modules.semi_markov import (
    NEG,
    check_feasible,
    event_barrier,
    segment_lengths,
    segment_marginals,
    viterbi,
)


def mlp(inputs: int, hidden: int, outputs: int, layers: int = 2) -> nn.Sequential:
    """``layers`` hidden ELU layers of ``hidden`` units, then a linear output."""
    blocks, width = [], inputs
    for _ in range(layers):
        blocks += [nn.Linear(width, hidden), nn.ELU()]
        width = hidden
    return nn.Sequential(*blocks, nn.Linear(width, outputs))


def legendre_increments(horizon: int, degree: int) -> torch.Tensor:
    """``[horizon, degree]``: P_j(τ_{k+1}) − P_j(τ_k) for Legendre polynomials P_1..P_degree on
    the phase τ_k = 2k / horizon − 1 (k steps since the option began). A position path
    ``s_i + Σ_j w_j (P_j(τ) − P_j(−1))`` starts at s_i; these are its per-step differences."""
    tau = torch.linspace(-1.0, 1.0, horizon + 1, dtype=torch.float64)
    polys = [torch.ones_like(tau), tau]
    for n in range(1, degree):
        polys.append(((2 * n + 1) * tau * polys[n] - n * polys[n - 1]) / (n + 1))
    values = torch.stack(polys[1 : degree + 1], -1)
    return (values[1:] - values[:-1]).float()


class SegmentDecoder(nn.Module):
    """π for one option: actions a_{i+k}, k = 0 … horizon−1, from (z, s_i) by a basis-function head.

    An MLP maps ``concat(z, s_i)`` to the weights of ``degree`` Legendre polynomials in the
    option's phase per action dim, anchored at the start state (a DMP-like primitive with a
    learned, state-dependent forcing term). The action scale is one learned scalar shared by all
    dims and steps (homoscedastic): it cannot shrink on idle dims and ignore the moving ones,
    the trap of a per-step learned scale; ``floor`` keeps it above a data-set fraction.
    ``action_unit`` (one entry per action dim, default all 1) scores each dim in its own unit:
    the likelihood is that of a / unit, with its Jacobian, and the means are in the data's units.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        z_dim: int,
        horizon: int,
        *,
        hidden_size: int = 128,
        degree: int = 6,
        init_scale: float = 0.1,
        floor: float = 1e-3,
        action_unit: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        self.action_dim, self.degree, self.horizon = action_dim, degree, horizon
        self.register_buffer("unit", action_units(action_unit, action_dim), persistent=False)
        self.from_code = nn.Linear(z_dim, hidden_size)
        self.from_start = nn.Linear(state_dim, hidden_size, bias=False)  # once per start, not per candidate
        self.weights = nn.Sequential(nn.ELU(), nn.Linear(hidden_size, hidden_size), nn.ELU(),
                                     nn.Linear(hidden_size, degree * action_dim))
        self.register_buffer("basis", legendre_increments(horizon, degree))
        # log σ = SCALE_SPEED · θ: Adam's steps in θ are about lr, so σ adapts SCALE_SPEED × faster
        # than the weights (it is one number that every likelihood term pulls on)
        self.log_scale = nn.Parameter(torch.tensor(math.log(init_scale) / self.SCALE_SPEED))
        self.floor = float(floor)

    SCALE_SPEED = 10.0

    @property
    def scale(self) -> torch.Tensor:
        return (self.SCALE_SPEED * self.log_scale).exp().clamp_min(self.floor)

    def basis_weights(self, z: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Basis weights ``[..., degree, action_dim]`` of options with codes z from states ``start``
        (``start`` broadcasts against z's leading dims, e.g. ``[B, T, 1, D]`` for ``[B, T, L, Z]``)."""
        return self.weights(self.from_code(z) + self.from_start(start)).unflatten(-1, (self.degree, self.action_dim))

    def forward(self, z: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Mean actions ``[..., horizon, action_dim]`` of options with codes z from states ``start``."""
        return torch.einsum("kj,...jd->...kd", self.basis, self.basis_weights(z, start)) * self.unit

    def segment_statistics(self, windows: torch.Tensor, lengths: torch.Tensor,
                           fit: bool = False) -> dict[str, torch.Tensor]:
        """The data's sums over each candidate's steps (no gradient: they hold no parameters).

        ``windows [B, T, horizon, D]`` holds a_{i+k} (zero past a row's end), ``lengths
        [num_lengths]``. Returns ``energy`` Σ_k |a_k|² ``[B, T, nL]``, ``projected`` Σ_k Ψ_kj a_k
        ``[B, T, nL, degree, D]``, ``gram`` Σ_k Ψ_kj Ψ_km ``[nL, degree, degree]`` and (``fit=True``) ``fit``, each
        candidate's actions in an orthonormal basis of its span ``[B, T, nL, degree, D]`` (C⁻¹ Σ_k Ψ a
        with gram = C Cᵀ: the least-squares fit's coordinates, well scaled even where the
        polynomials are nearly collinear over a short option).
        """
        upto = (torch.arange(self.horizon, device=windows.device) < lengths[:, None]).to(windows.dtype)
        with torch.no_grad():
            windows = windows / self.unit
            energy = torch.einsum("lk,btkd->btl", upto, windows.pow(2))
            projected = torch.einsum("lk,kj,btkd->btljd", upto, self.basis, windows)
            gram = torch.einsum("lk,kj,km->ljm", upto, self.basis, self.basis)
            if not fit:
                return {"energy": energy, "projected": projected, "gram": gram}
            ridge = 1e-6 * gram.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] * torch.eye(self.degree, device=gram.device)
            whiten = torch.linalg.inv(torch.linalg.cholesky(gram.double() + ridge)).to(gram.dtype)
            fit = torch.einsum("ljm,btlmd->btljd", whiten, projected)
        return {"energy": energy, "projected": projected, "gram": gram, "fit": fit}

    def segment_log_likelihood(self, z: torch.Tensor, start: torch.Tensor, stats: dict[str, torch.Tensor],
                               lengths: torch.Tensor) -> torch.Tensor:
        """Σ_{k<L} log N(a_{i+k} | mean_k, σ²) of every candidate ``[B, T, num_lengths]``.

        ``z [B, T, num_lengths, Z]``, ``start [B, T, D]``, ``stats`` from
        :meth:`segment_statistics`, ``lengths [num_lengths]``. With mean_k = Σ_j Ψ_kj w_j the squared
        error expands into Σ_k |a_k|² − 2 Σ_j w_j·(Σ_k Ψ_kj a_k) + Σ_jm w_j·w_m (Σ_k Ψ_kj Ψ_km): the
        sums over k depend on the data and L alone, so each candidate costs O(degree² · D)
        instead of O(L · D) — the same value, exactly, without the per-step means.
        """
        w = self.basis_weights(z, start.unsqueeze(2))  # [B, T, num_lengths, degree, D]
        cross = (w * stats["projected"]).sum((-1, -2))
        quadratic = (w * torch.einsum("ljm,btlmd->btljd", stats["gram"], w)).sum((-1, -2))
        sq = (stats["energy"] - 2 * cross + quadratic).clamp_min(0.0)
        scale = self.scale
        return (-0.5 * sq / scale**2 - lengths * self.action_dim * (scale.log() + 0.5 * math.log(2 * math.pi))
                - lengths * self.unit.log().sum())


class SpanEncoder(nn.Module):
    """q(z | τ, i, L): a bi-LSTM over (s_t, a_t) and an MLP over each candidate span's features.

    A span's features are the differences of the forward states across it (``h→[e] − h→[i−1]``)
    and of the backward states (``h←[i] − h←[e+1]``), its start state and its relative length:
    O(1) per candidate, so all T × num_lengths candidates cost one LSTM pass. The differences
    carry what the LSTMs read inside the span, but the LSTM states also saw the context before
    (forward) and after (backward) it, so z is a posterior given the span *in* its trajectory,
    not of the span alone (documented in docs/method.md).
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        z_dim: int,
        *,
        hidden_size: int = 128,
        num_layers: int = 2,
        min_scale: float = 1e-3,
        fit_degree: int = 0,
        observation_key: NestedKey = K.OBSERVATION,
        action_key: NestedKey = K.ACTION,
        mask_key: NestedKey = K.MASK,
    ) -> None:
        super().__init__()
        self.lstm = BidirectionalEncoder(
            [observation_key, action_key], state_dim + action_dim, ("q", "features"),
            hidden_size=hidden_size, num_layers=num_layers, mask_key=mask_key,
        )
        # The head's first layer is linear in the span's features, so it is applied per step
        # (O(T)) and differenced per candidate, instead of once per candidate (O(T × lengths)).
        self.project = nn.Linear(2 * hidden_size, hidden_size)
        self.project_start = nn.Linear(state_dim, hidden_size, bias=False)
        self.project_length = nn.Linear(1, hidden_size, bias=False)
        # fit_degree > 0: q also reads each candidate's actions in an orthonormal basis of its span
        # (the least-squares fit π would make with an unlimited code: sufficient statistics)
        self.project_fit = nn.Linear(fit_degree * action_dim, hidden_size, bias=False) if fit_degree else None
        self.head = nn.Sequential(nn.ELU(), nn.Linear(hidden_size, hidden_size), nn.ELU(),
                                  nn.Linear(hidden_size, 2 * z_dim))
        self.hidden_size, self.min_scale = hidden_size, min_scale

    def forward(self, tensordict: TensorDictBase, lengths: torch.Tensor, max_length: int,
                fit: torch.Tensor | None = None):
        """z loc and scale ``[B, T, num_lengths, Z]`` for every candidate (start, length);
        ``fit [B, T, num_lengths, degree, D]``: the candidates' least-squares fit coordinates."""
        mask = tensordict.get(self.lstm.mask_key)
        features = self.lstm(tensordict.copy()).get(self.lstm.out_keys[0]) * mask.unsqueeze(-1)
        B, T, H = features.shape[0], features.shape[1], self.hidden_size
        weight = self.project.weight
        fwd_proj = features[..., :H] @ weight[:, :H].T
        bwd_proj = features[..., H:] @ weight[:, H:].T
        pad = features.new_zeros(B, max_length + 1, H)
        fwd = torch.cat([features.new_zeros(B, 1, H), fwd_proj, pad], 1)  # fwd[j + 1] ∝ h→[j]
        bwd = torch.cat([bwd_proj, pad], 1)  # bwd[j] ∝ h←[j], 0 past the row
        # span[b, i, l] from shifted slices (one per length): cheaper to differentiate than a gather
        ahead = [int(n) for n in lengths]
        span = torch.stack([fwd[:, n : n + T] - bwd[:, n : n + T] for n in ahead], 2) + (bwd[:, :T] - fwd[:, :T]).unsqueeze(2)
        per_start = self.project_start(tensordict.get(self.lstm.input_keys[0])) + self.project.bias
        per_length = self.project_length((lengths.float() / max_length).unsqueeze(-1))
        hidden = span + per_start.unsqueeze(2) + per_length
        if self.project_fit is not None:
            hidden = hidden + self.project_fit(fit.flatten(-2))
        loc, raw = self.head(hidden).chunk(2, -1)
        return loc, F.softplus(raw) + self.min_scale


OptionDecoder = SegmentDecoder | PrimitiveMixture  # π of one option, played by OptionPlayer


class SegmentalPosterior(TensorDictModuleBase):
    """q and π of the segmental model, scored together: every candidate option's score, and the
    exact posterior over segmentations they define.

    Two option models: π a :class:`SegmentDecoder` with an amortised span encoder q(z | option),
    each candidate scored by its ELBO with z sampled from q (the default); or π a
    :class:`PrimitiveMixture` (``preset=primitives``), whose every candidate's evidence is exact
    (types and parameters summed out, no encoder).

    Writes (forward): ``option_b_key`` (the MAP option starts, Viterbi), ``option_z_key`` (each
    MAP option's code, held within it), ``("option", "b_prob")`` (the posterior marginal of
    an option starting at each step: q's Bernoulli b), ``("option", "length")`` (the MAP
    option's length at its start, 0 elsewhere) and, with primitives, ``("option", "type")``
    (the MAP option's primitive type, held within it).

    Args:
        encoder: the span encoder q(z | τ, i, L) (``None`` with a :class:`PrimitiveMixture`).
        decoder: π's option model.
        min_length, max_length: the option-length bounds.
        kl_weight: β on KL(q(z | segment) ‖ N(0, I)) (1: each option's code is paid in full,
            a description length).
        option_cost: extra nats per option (a prior on the number of options).
        learn_durations: learn the duration prior log p(L) (else uniform over the allowed lengths).
        event_key: where a batch may hold its recorded command events (``[B, T]`` bool,
            :class:`~tvirl.data.transforms.CommandEvents`); where it does, every event an option can
            start at (:func:`~tvirl.modules.semi_markov.kept_events`) starts one. ``None``: ignore them.

    ``length_limit`` (settable, e.g. by a schedule; ``None``: ``max_length``) bars the candidates
    longer than it: a length curriculum that lets training begin with short options, so that the
    primitives first learn the short motions a long option could only blur, and adopt long options
    only where the evidence prefers them (docs/method.md). It never goes below ``2 · min_length − 1``,
    so every trajectory of ``min_length`` steps or more stays tileable.
    """

    def __init__(
        self,
        encoder: SpanEncoder | None,
        decoder: OptionDecoder,
        *,
        min_length: int,
        max_length: int,
        kl_weight: float = 1.0,
        option_cost: float = 0.0,
        learn_durations: bool = False,
        event_key: NestedKey | None = K.COMMAND_EVENT,
        observation_key: NestedKey = K.OBSERVATION,
        action_key: NestedKey = K.ACTION,
        mask_key: NestedKey = K.MASK,
        option_b_key: NestedKey = K.OPTION_B,
        option_z_key: NestedKey = K.OPTION_Z,
    ) -> None:
        super().__init__()
        if not 1 <= min_length <= max_length:
            raise ValueError(f"option lengths must satisfy 1 <= min <= max, got {min_length}, {max_length}")
        if decoder.horizon < max_length:
            raise ValueError(f"the decoder's horizon {decoder.horizon} is shorter than max_length {max_length}")
        if (encoder is None) != isinstance(decoder, PrimitiveMixture):
            raise ValueError("SegmentalPosterior takes a PrimitiveMixture without an encoder, or a SegmentDecoder "
                             f"with a SpanEncoder; got {type(encoder).__name__} and {type(decoder).__name__}")
        if isinstance(decoder, PrimitiveMixture) and (decoder.min_length, decoder.horizon) != (min_length, max_length):
            raise ValueError(f"the primitives' lengths {decoder.min_length}..{decoder.horizon} differ from the "
                             f"posterior's {min_length}..{max_length}")
        self.encoder, self.decoder = encoder, decoder
        self.min_length, self.max_length = int(min_length), int(max_length)
        self.kl_weight, self.option_cost = float(kl_weight), float(option_cost)
        # log p(L): uniform over the allowed lengths, or learned (maximum likelihood through log Z,
        # which pulls it towards the posterior's expected duration counts, as EM would)
        logits = torch.zeros(self.num_lengths)
        self.duration_logits = nn.Parameter(logits) if learn_durations else None
        if not learn_durations:
            self.register_buffer("_uniform_logits", logits)
        self.observation_key, self.action_key, self.mask_key = observation_key, action_key, mask_key
        self.event_key = event_key  # optional: read where present, so not one of in_keys
        self.option_b_key, self.option_z_key = option_b_key, option_z_key
        self.in_keys = [observation_key, action_key, mask_key]
        self.out_keys = [option_b_key, option_z_key, ("option", "b_prob"), ("option", "length")]
        if encoder is None:
            self.out_keys.append(("option", "type"))
        self._length_limit: int | None = None

    @property
    def length_limit(self) -> int:
        """The longest option candidates may take now (``max_length`` unless a curriculum lowered it)."""
        return self.max_length if self._length_limit is None else self._length_limit

    @length_limit.setter
    def length_limit(self, value: float | None) -> None:
        self._length_limit = None if value is None else int(
            min(self.max_length, max(2 * self.min_length - 1, round(float(value)))))

    @property
    def num_lengths(self) -> int:
        return self.max_length - self.min_length + 1

    @property
    def log_duration_prior(self) -> torch.Tensor:
        """log p(L) ``[num_lengths]``."""
        logits = self.duration_logits if self.duration_logits is not None else self._uniform_logits
        return torch.log_softmax(logits, 0)

    def segment_scores(self, tensordict: TensorDictBase, sample: bool = True) -> dict[str, torch.Tensor]:
        """Every candidate's ``score [B, T, num_lengths]`` (its log evidence, or ELBO, plus the
        duration prior and the option cost), its ``log_likelihood`` part and the row lengths;
        with the amortised encoder also ``kl``, the codes ``loc`` ``[B, T, num_lengths, Z]``, the
        sampled ``z`` and q's ``scale`` (``sample``: z by rsample, else its mean); with primitives
        ``type_log_posterior`` and what their codes are read from (:meth:`option_codes` reads
        either model's)."""
        mask = tensordict.get(self.mask_key)
        rows = mask.sum(-1)
        check_feasible(rows, self.min_length, self.num_lengths)
        lengths = segment_lengths(self.min_length, self.num_lengths, mask.device)
        observation, action = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        B, T = mask.shape
        padded = torch.cat([action * mask.unsqueeze(-1), action.new_zeros(B, self.decoder.horizon, action.shape[-1])], 1)
        windows = padded.unfold(1, self.decoder.horizon, 1)[:, :T].transpose(-1, -2)  # [B, T, horizon, D]
        prior = self.log_duration_prior - self.option_cost
        if self.length_limit < self.max_length:  # the curriculum's barred lengths
            prior = torch.where(lengths > self.length_limit, NEG, prior)
        events = None if self.event_key is None else tensordict.get(self.event_key, None)
        if events is not None:  # recorded command switches start options
            prior = prior + event_barrier(events, rows, self.min_length, self.num_lengths).to(prior)
        if self.encoder is None:
            parts = self.decoder.segment_evidence(windows, observation, mask)
            return {"score": parts["evidence"] + prior, "log_likelihood": parts["evidence"], "rows": rows,
                    **{key: value for key, value in parts.items() if key != "evidence"}}
        stats = self.decoder.segment_statistics(windows, lengths, fit=self.encoder.project_fit is not None)
        loc, scale = self.encoder(tensordict, lengths, self.max_length, fit=stats.get("fit"))
        z = loc + scale * torch.randn_like(loc) if sample else loc
        log_likelihood = self.decoder.segment_log_likelihood(z, observation, stats, lengths)
        kl = 0.5 * (loc.pow(2) + scale.pow(2) - 1.0).sum(-1) - scale.log().sum(-1)
        score = log_likelihood - self.kl_weight * kl + prior
        return {"score": score, "log_likelihood": log_likelihood, "kl": kl, "z": z, "loc": loc, "scale": scale,
                "rows": rows}

    def option_codes(self, parts: dict[str, torch.Tensor], index: torch.Tensor, sample: bool = False) -> torch.Tensor:
        """The codes ``[B, T, code]`` of one candidate per start, ``index [B, T]`` its length index
        (e.g. the MAP option's): q's mean code (``sample``: the sampled z) with the amortised encoder,
        the primitives' code (type, parameters' posterior mean, length) otherwise. No gradient."""
        if self.encoder is None:
            return self.decoder.codes(parts, index.unsqueeze(-1)).squeeze(2)
        z = (parts["z"] if sample else parts["loc"]).detach()
        return z.gather(2, index.view(*index.shape, 1, 1).expand(-1, -1, 1, z.shape[-1])).squeeze(2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the MAP options and the posterior start marginals (no gradient)."""
        with torch.no_grad():
            sample = exploration_type() == ExplorationType.RANDOM
            parts = self.segment_scores(tensordict, sample=sample)
            score, rows = parts["score"], parts["rows"]
            starts, length = viterbi(score, rows, self.min_length)
            marginals = segment_marginals(score, rows, self.min_length)
            chosen = (length - self.min_length).clamp_min(0)
            z_start = self.option_codes(parts, chosen, sample=sample)
            tensordict.set(self.option_b_key, starts)
            tensordict.set(self.option_z_key, hold(z_start, starts))
            tensordict.set(("option", "b_prob"), marginals.sum(-1))
            tensordict.set(("option", "length"), length)
            if self.encoder is None:
                kind = self.decoder.types(parts, chosen.unsqueeze(-1))
                tensordict.set(("option", "type"), hold(kind, starts).squeeze(-1))
        return tensordict

    def type_counts(self, tensordict: TensorDictBase) -> torch.Tensor:
        """How many of the MAP options of ``tensordict``'s trajectories each primitive type draws
        ``[K]`` (evaluation mode, no gradient; the module's mode is restored). The usage of a type
        as the data's segmentation sees it, which the prior softmax(type_logits) only follows slowly."""
        if self.encoder is not None:
            raise ValueError("type_counts needs primitive types (a PrimitiveMixture decoder)")
        training = self.training
        self.eval()
        try:
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                out = self(tensordict.copy())
        finally:
            self.train(training)
        starts = out.get(self.option_b_key).bool() & out.get(self.mask_key).bool()
        kind = out.get(("option", "type"))[starts]
        return torch.bincount(kind.flatten(), minlength=self.decoder.num_primitives).to(torch.get_default_dtype())


class OptionPlayer:
    """Plays options open loop: at an option start π draws the whole option from the current
    (predicted) state, then each step adds the option's next action (s_{t+1} = s_t + a_t)."""

    def __init__(self, decoder: OptionDecoder, start: torch.Tensor) -> None:
        self.decoder, self.state = decoder, start
        self.plan: torch.Tensor | None = None
        self.k = torch.zeros(start.shape[0], dtype=torch.long, device=start.device)
        self.rows = torch.arange(start.shape[0], device=start.device)

    @torch.no_grad()
    def step(self, new: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """One step: options start where ``new`` [B] (with codes z [B, Z]); returns a_t."""
        if self.plan is None or bool(new.any()):
            fresh = self.decoder(z, self.state)
            self.plan = fresh if self.plan is None else torch.where(new.view(-1, 1, 1), fresh, self.plan)
            self.k = torch.where(new, torch.zeros_like(self.k), self.k)
        action = self.plan[self.rows, self.k.clamp_max(self.decoder.horizon - 1)]
        self.state, self.k = self.state + action, self.k + 1
        return action


def segment_rollout(decoder: OptionDecoder, start: torch.Tensor, option_b: torch.Tensor,
                    option_z: torch.Tensor) -> torch.Tensor:
    """Open-loop states ``[B, T+1, D]`` from ``start [B, D]`` with given options (e.g. q's MAP
    starts and codes): each option is drawn from the *predicted* state at its start."""
    player, states = OptionPlayer(decoder, start), [start]
    for t in range(option_b.shape[1]):
        player.step(option_b[:, t].bool(), option_z[:, t])
        states.append(player.state)
    return torch.stack(states, 1)


def make_segmental_modules(config: TVIModelConfig, **key_overrides: NestedKey) -> tuple[SegmentalPosterior, HighLevelPolicy]:
    """Build the exact estimator's model from its config: the segmental posterior (π's option
    model — a span encoder with a segment decoder by default, or primitives — scored together) and
    η (which also reads the option's age and clones the MAP options' codes).

    ``config.action_rms`` (the training actions' RMS std over dims) sets π's initial action scale
    and its floor (10⁻³ of it), so the likelihood has the data's units; ``config.action_unit()`` each
    dim's unit relative to it (``model.action_units=per_dim``). ``key_overrides``:
    ``observation_key``, ``action_key``, ``mask_key``, ``option_b_key``, ``option_z_key`` (q and η)
    and η's own keys (``prev_action_key``, ``prev_b_key``, ``prev_z_key``, ``option_steps_key``,
    ``task_key``, ``context_key``).
    """
    c, lengths = config, config.option_lengths
    q_names = ("observation_key", "action_key", "mask_key", "option_b_key", "option_z_key")
    eta_names = ("observation_key", "prev_action_key", "prev_b_key", "prev_z_key", "option_steps_key",
                 "option_b_key", "option_z_key", "task_key", "context_key")
    unknown = set(key_overrides) - set(q_names) - set(eta_names)
    if unknown:
        raise TypeError(f"make_segmental_modules got unknown key arguments {sorted(unknown)}")
    q_keys = {k: v for k, v in key_overrides.items() if k in q_names}
    if c.segment_model == "primitives":
        encoder = None
        decoder = PrimitiveMixture(c.state_dim, c.action_dim, min_length=lengths.min, max_length=lengths.max,
                                   num_primitives=c.num_primitives, parameter_dim=c.primitive_dim,
                                   degree=c.degree, harmonics=c.basis_harmonics, hidden_size=c.hidden_size,
                                   init_scale=c.action_rms, floor=1e-3 * c.action_rms, action_unit=c.action_unit(),
                                   code=c.option_code, amplitude_scale=c.amplitude_scale)
        code_dim = decoder.code_dim
    else:
        encoder = SpanEncoder(c.state_dim, c.action_dim, c.z_dim, hidden_size=c.hidden_size,
                              num_layers=c.num_layers, min_scale=c.min_scale,
                              fit_degree=c.degree if c.fit_features else 0,
                              **{k: v for k, v in q_keys.items() if k in ("observation_key", "action_key", "mask_key")})
        decoder = SegmentDecoder(c.state_dim, c.action_dim, c.z_dim, lengths.max, hidden_size=c.hidden_size,
                                 degree=c.degree, init_scale=c.action_rms, floor=1e-3 * c.action_rms,
                                 action_unit=c.action_unit())
        code_dim = c.z_dim
    posterior = SegmentalPosterior(encoder, decoder, min_length=lengths.min, max_length=lengths.max,
                                   kl_weight=c.kl_weight, option_cost=c.option_cost,
                                   learn_durations=c.learn_durations,
                                   event_key=K.COMMAND_EVENT if c.command_events else None, **q_keys)
    eta = HighLevelPolicy(c.state_dim, c.action_dim, hidden_size=c.high_level_hidden_size or c.hidden_size,
                          num_layers=c.high_level_num_layers or c.num_layers, z_dim=code_dim,
                          option_lengths=lengths, min_scale=c.min_scale, context_dim=c.context_dim,
                          num_tasks=c.num_tasks, task_embedding_dim=c.task_embedding_dim, read_option_steps=True,
                          **{k: v for k, v in key_overrides.items() if k in eta_names})
    return posterior, eta


def high_level_rollout(high_level: HighLevelPolicy, decoder: OptionDecoder,
                       batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """η chooses every option from s_0 and its own history; π draws each from its predicted start.

    ``batch`` is a ``[B, T]`` batch of demonstrations: only its first state is used, and the task
    id and context where η reads them (the demonstration's own, step by step). Returns the
    open-loop states ``[B, T + 1, D]`` and η's option starts ``[B, T]`` (greedy b, mean z). η runs
    in step mode, carrying its LSTM state, a_{t-1}, z_{t-1}, b_{t-1} and the option counter as
    :class:`~tvirl.modules.CarryOptionState` does.
    """
    eta, (B, T) = high_level, batch.shape
    obs_key, prev_action_key = eta.core.input_keys[:2]  # η's s_t and a_{t-1}
    carried = {eta.option_b_key, eta.option_z_key, obs_key, prev_action_key, eta.prev_z_key, eta.prev_b_key,
               eta.option_steps_key}
    given = [key for key in external_in_keys([eta]) if key not in carried and key in batch.keys(True)]
    start = batch.get(obs_key)[:, 0]
    td = TensorDict({
        obs_key: start,
        prev_action_key: start.new_zeros(B, decoder.action_dim),
        eta.prev_z_key: start.new_zeros(B, eta.z_dim),
        eta.prev_b_key: torch.zeros(B, dtype=torch.bool, device=start.device),
        eta.option_steps_key: torch.zeros(B, dtype=torch.long, device=start.device),
    }, batch_size=[B])
    player, states, starts = OptionPlayer(decoder, start), [start], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False), torch.no_grad():
        for t in range(T):
            for key in given:
                td.set(key, batch.get(key)[:, t])
            td = eta(td)
            b, z = td.get(eta.option_b_key).bool(), td.get(eta.option_z_key)
            action = player.step(b, z)
            states.append(player.state)
            starts.append(b)
            steps = td.get(eta.option_steps_key)
            td = TensorDict({
                obs_key: player.state, prev_action_key: action, eta.prev_z_key: z, eta.prev_b_key: b,
                eta.option_steps_key: torch.where(b, torch.ones_like(steps), steps + 1),
                **{key: td.get(("next", *_as_tuple(key))) for key in eta.core.hidden_keys},
            }, batch_size=[B])
    return torch.stack(states, 1), torch.stack(starts, 1)


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)
