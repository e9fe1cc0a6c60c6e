"""π as a mixture of linear-Gaussian movement primitives: every option's evidence in closed form.

An option of ``L`` steps from state ``s_i`` is drawn by one of ``K`` primitive types. A type
``k`` is a DMP-like position path in the option's own phase τ = 2k/L − 1 (the canonical
system of a DMP, from −1 to 1 over the option), anchored at ``s_i``: Legendre polynomials
P_1..P_degree per action dim (and, with ``harmonics``, periodic paths: the rhythmic DMP's family),
whose weights are affine in the option's parameters z::

    a_{i+j} = Σ_n Ψ_L[j, n] · (c_k(s_i) + A_k z)[n]  +  ε,   z ~ N(0, I),  ε ~ N(0, σ² I)

``c_k(s_i)`` (an MLP of the start state) is the type's mean motion from there (e.g. "go home"),
``A_k`` spans the motions its parameters add (e.g. "reach some goal"). Because the actions are
linear-Gaussian in z, the option's evidence p(a_{i:i+L} | s_i, L, k) — z integrated out — is a
Gaussian with a low-rank covariance, computed exactly from the candidate's sufficient statistics
(Woodbury, ``parameter_dim``² per candidate and type); the type is summed out exactly too. So the
segmental posterior needs no amortised q(z | option) and no sampled z: boundaries, types and
parameters are all inferred exactly, and the gradient is the exact gradient of log p(τ).
The Occam factor of each option (the log-determinant) is its description length, set by the
data's own scale σ and the primitives' spread: no hand-set cost per option is needed.

Mixtures fit by gradient keep the types they start with: a type that explains little gets no
gradient and never recovers, and one broad type takes every skill it can draw. ``type_mixing``
(ε, annealed to 0 by the recipe) shares every option's gradient among the types as
(1 − ε)·posterior + ε/K — the value, and so the posterior over boundaries, stays exact — so
that every type keeps learning. Uniform shares teach every weak type the same average motion,
though, so some types still die while one draws several skills; :meth:`PrimitiveMixture.split_type`
(called by the recipe's ``TypeSplitting`` hook) then gives a dead type half of the heaviest one,
the two dividing its span's directions, and they specialise.

A MAP option is summarised by its **code**, which is what η clones and what
:meth:`PrimitiveMixture.forward` plays back: ``code="type"`` ``[one-hot type (K) | z's posterior mean
(Z) | (with ``amplitude_scale``, E[α]) | L / L_max]``, or ``code="path"`` ``[the path's basis weights c_k(s_i) + A_k E[z] (num_basis · D) |
L / L_max]``, the motion itself, whichever type drew it: types that split one skill between them
across demonstrations give one target to clone, not several (docs/method.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from tvirl.modules._common import action_units
from tvirl.modules.config import OPTION_CODES


def legendre_values(tau: torch.Tensor, degree: int) -> torch.Tensor:
    """``[..., degree]``: P_1(τ) … P_degree(τ) (Bonnet's recursion)."""
    polys = [torch.ones_like(tau), tau]
    for n in range(1, degree):
        polys.append(((2 * n + 1) * tau * polys[n] - n * polys[n - 1]) / (n + 1))
    return torch.stack(polys[1 : degree + 1], -1)


def harmonic_values(tau: torch.Tensor, harmonics: int) -> torch.Tensor:
    """``[..., 2 · harmonics]``: sin(mπ(τ + 1)) and 1 − cos(mπ(τ + 1)), m = 1 … harmonics — the
    rhythmic DMP's periodic paths, m cycles per option, zero at the option's start."""
    phase = math.pi * (tau.unsqueeze(-1) + 1) * torch.arange(1, harmonics + 1, dtype=tau.dtype, device=tau.device)
    return torch.cat([phase.sin(), 1 - phase.cos()], -1)


def phase_basis(min_length: int, max_length: int, degree: int, harmonics: int = 0) -> torch.Tensor:
    """``[num_lengths, max_length, degree + 2 · harmonics]``: per option length L, the per-step
    differences f(τ_{j+1}) − f(τ_j) of the Legendre polynomials P_1..P_degree (discrete motions)
    and of ``harmonics`` periodic paths (rhythmic ones, :func:`harmonic_values`) on the option's
    phase τ_j = 2j/L − 1, j < L (zero past L). A path ``s_i + Σ_n w_n (f_n(τ) − f_n(−1))`` starts
    at s_i and ends at τ = 1 when the option does, whatever its length."""
    out = torch.zeros(max_length - min_length + 1, max_length, degree + 2 * harmonics, dtype=torch.float64)
    for row, length in enumerate(range(min_length, max_length + 1)):
        tau = torch.linspace(-1.0, 1.0, length + 1, dtype=torch.float64)
        values = torch.cat([legendre_values(tau, degree), harmonic_values(tau, harmonics)], -1)
        out[row, :length] = values[1:] - values[:-1]
    return out.float()


def basis_weights(design: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The least-squares weights ``[J, D]`` of ``target [L, D]`` in ``design [L, J]``, minimum-norm
    where L < J (an option shorter than its basis). By the pseudo-inverse: ``torch.linalg.lstsq``'s
    CPU default (gelsy) is not deterministic for such systems, and CUDA's solves none."""
    return torch.linalg.pinv(design) @ target


class _SquaredNorm(torch.autograd.Function):
    """|v|² over the last dim, with a one-pass backward (2 v · grad): the explained energy of every
    candidate and type is the largest tensor of the evidence, so its backward is worth fusing."""

    @staticmethod
    def forward(ctx, v: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(v)
        return torch.linalg.vecdot(v, v)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (v,) = ctx.saved_tensors
        return v * (2 * grad).unsqueeze(-1)


def _squared_norm(v: torch.Tensor) -> torch.Tensor:
    return _SquaredNorm.apply(v)


class _PairProducts(torch.autograd.Function):
    """|u|², |m|² and u·m over the last dim in one pass, with a fused backward (the amplitude's
    terms: the same tensor sizes as :class:`_SquaredNorm`'s, so the same reason to fuse)."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ctx.save_for_backward(u, m)
        return torch.linalg.vecdot(u, u), torch.linalg.vecdot(m, m), torch.linalg.vecdot(u, m)

    @staticmethod
    def backward(ctx, g_uu: torch.Tensor, g_mm: torch.Tensor, g_um: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u, m = ctx.saved_tensors
        g_um = g_um.unsqueeze(-1)
        return (torch.addcmul(m * g_um, u, (2 * g_uu).unsqueeze(-1)),
                torch.addcmul(u * g_um, m, (2 * g_mm).unsqueeze(-1)))


class PrimitiveMixture(nn.Module):
    """π for one option, and every candidate option's exact evidence (see the module docstring).

    Args:
        state_dim, action_dim: s and a dims.
        min_length, max_length: the option-length bounds (the basis is built per length).
        num_primitives: K, the number of primitive types.
        parameter_dim: Z, each type's continuous parameters (default: action_dim, so a type can
            move every dim on its own).
        degree: Legendre polynomials per action dim.
        harmonics: periodic paths per action dim (m = 1 … harmonics cycles per option, a sine and a
            cosine each): an oscillation of two cycles needs degree ≥ 8 without them.
        hidden_size: the width of the start-state MLP c(s).
        init_scale: σ's initial value (the data's action RMS); ``floor``: σ's lower bound.
        action_unit: each action dim's unit (default all 1): the evidence is that of a / unit, with
            its Jacobian; played-back actions are in the data's units.
        code: what a MAP option's code holds, one of :data:`~tvirl.modules.config.OPTION_CODES` (module docstring).
        amplitude_scale: each option scales its type's mean motion by an amplitude α ~ N(1, τ_k²),
            summed out exactly like z, τ_k learned per type from this start (0: α = 1). With
            it a type can also draw its motion slowed to a stop or held (α ≈ 0) from states where
            it usually moves: without it no type drew PickPlaceCan's release, whose arm is still
            where every type's c(s) predicts a motion (docs/method.md).
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        *,
        min_length: int,
        max_length: int,
        num_primitives: int = 8,
        parameter_dim: int | None = None,
        degree: int = 6,
        harmonics: int = 0,
        hidden_size: int = 64,
        init_scale: float = 0.1,
        floor: float = 1e-3,
        action_unit: Sequence[float] | None = None,
        code: str = "type",
        amplitude_scale: float = 0.0,
    ) -> None:
        super().__init__()
        if code not in OPTION_CODES:
            raise ValueError(f"PrimitiveMixture: code must be one of {list(OPTION_CODES)}, got {code!r}")
        self.code = code
        self.action_dim, self.degree, self.harmonics = action_dim, int(degree), int(harmonics)
        self.num_basis = self.degree + 2 * self.harmonics  # basis functions per action dim
        self.register_buffer("unit", action_units(action_unit, action_dim), persistent=False)
        self.min_length, self.horizon = int(min_length), int(max_length)
        self.num_primitives = int(num_primitives)
        self.parameter_dim = int(parameter_dim or action_dim)
        K, Z = self.num_primitives, self.parameter_dim
        self.mean = nn.Sequential(nn.Linear(state_dim, hidden_size), nn.ELU(), nn.Linear(hidden_size, hidden_size),
                                  nn.ELU(), nn.Linear(hidden_size, K * self.num_basis * action_dim))
        # random spans at the data's scale: the types start different and specialise by competing
        self.spans = nn.Parameter(torch.randn(K, self.num_basis, action_dim, Z) * init_scale)
        self.log_scale = nn.Parameter(torch.tensor(math.log(init_scale)))
        self.type_logits = nn.Parameter(torch.zeros(K))
        self.register_buffer("refills", torch.zeros(K, dtype=torch.long))  # times each type took half of another
        if not amplitude_scale >= 0:
            raise ValueError(f"PrimitiveMixture: amplitude_scale must be >= 0 (0: off), got {amplitude_scale}")
        self.log_amplitude_scale = (nn.Parameter(torch.full((K,), math.log(amplitude_scale)))
                                    if amplitude_scale > 0 else None)
        self.register_buffer("basis", phase_basis(min_length, max_length, self.degree, self.harmonics))
        self.floor = float(floor)
        self.type_mixing = 0.0  # ε: the share of every option's gradient spread evenly over the types

    @torch.no_grad()
    def split_type(self, source: int, target: int, noise: float = 0.1, generator: torch.Generator | None = None,
                   optimizer: torch.optim.Optimizer | None = None) -> None:
        """Divide type ``source`` into itself and type ``target`` (whose old parameters are dropped):
        both keep the source's mean motion c(s) and share its prior, and they take alternate singular
        directions of its span A (the 1st, 3rd, … stay, the 2nd, 4th, … move to the target), so their
        spans sum to the source's. A type that draws several skills along different directions (the
        gripper moves along one, ``sweep`` along another, ``hold`` along none) becomes two that each
        draw some of them more cheaply, and they specialise (docs/method.md). ``noise`` adds opposite
        random perturbations (relative to the span's RMS; the sum is unchanged) against ties. With the
        ``optimizer`` (Adam) the target's moment estimates are copied from the source's, so its first
        steps are no larger than the source's."""
        J, D = self.num_basis, self.action_dim
        for param, src, dst in self._type_slices(source, target):
            param[dst] = param[src]
        self.copy_moments(source, target, optimizer)
        shared = self.type_logits[source] - math.log(2.0)
        self.type_logits[source] = self.type_logits[target] = shared
        self.refills[target] += 1
        span = self.spans[source].reshape(J * D, -1)
        u, singular, vh = torch.linalg.svd(span, full_matrices=False)
        kick = torch.randn(span.shape, generator=generator).to(span) * noise * span.pow(2).mean().sqrt()
        for k, ranks, sign in ((source, slice(0, None, 2), 1.0), (target, slice(1, None, 2), -1.0)):
            self.spans[k] = ((u[:, ranks] * singular[ranks]) @ vh[ranks] + sign * kick).view_as(self.spans[k])

    def _type_slices(self, source: int, target: int) -> list[tuple[torch.Tensor, object, object]]:
        """(parameter, source index, target index) of every per-type parameter block."""
        J, D = self.num_basis, self.action_dim
        last = self.mean[-1]
        src_rows, dst_rows = (slice(k * J * D, (k + 1) * J * D) for k in (source, target))  # c's last-layer blocks
        slices = [(self.spans, source, target), (last.weight, src_rows, dst_rows),
                  (last.bias, src_rows, dst_rows), (self.type_logits, source, target)]
        if self.log_amplitude_scale is not None:
            slices.append((self.log_amplitude_scale, source, target))
        return slices

    @torch.no_grad()
    def copy_moments(self, source: int, target: int, optimizer: torch.optim.Optimizer | None) -> None:
        """Give type ``target`` the Adam moment estimates of type ``source`` (so that its first steps
        after a split or a merge are no larger than the source's)."""
        if optimizer is None:
            return
        for param, src, dst in self._type_slices(source, target):
            state = optimizer.state.get(param, {})
            for moment in ("exp_avg", "exp_avg_sq"):
                if moment in state:
                    state[moment][dst] = state[moment][src]

    @torch.no_grad()
    def fit_type(self, target: int, segments: Sequence[torch.Tensor], source: int) -> None:
        """Make type ``target`` (whose old parameters are dropped) the Gaussian of ``segments`` (a
        list of ``[L, D]`` action tensors, data units, each option-length long): its mean motion c
        is their mean path weights (state-independent), its span A their ``parameter_dim`` principal
        directions scaled to their spread, its prior type ``source``'s. The merge move's proposal:
        a type for the motions q now cuts in two (:class:`~tvirl.trainers.TypeMerging`)."""
        J, D, Z = self.num_basis, self.action_dim, self.parameter_dim
        weights = []
        for segment in segments:
            length = segment.shape[0]
            if not self.min_length <= length <= self.horizon:
                raise ValueError(f"fit_type: a segment of {length} steps is outside the option lengths "
                                 f"[{self.min_length}, {self.horizon}]")
            basis = self.basis[length - self.min_length, :length]
            weights.append(basis_weights(basis, (segment / self.unit).to(basis)).flatten())
        weights = torch.stack(weights)  # [N, J·D]
        mean = weights.mean(0)
        _, singular, vh = torch.linalg.svd(weights - mean, full_matrices=False)
        rank = min(Z, singular.numel())
        span = torch.zeros(J * D, Z, dtype=weights.dtype, device=weights.device)
        span[:, :rank] = vh[:rank].T * (singular[:rank] / math.sqrt(len(segments)))
        last = self.mean[-1]
        rows = slice(target * J * D, (target + 1) * J * D)
        self.spans[target] = span.view(J, D, Z).to(self.spans)
        last.weight[rows] = 0.0
        last.bias[rows] = mean.to(last.bias)
        self.type_logits[target] = self.type_logits[source]
        if self.log_amplitude_scale is not None:
            self.log_amplitude_scale[target] = self.log_amplitude_scale[source]
        self.refills[target] += 1

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        state_dict.setdefault(prefix + "refills", torch.zeros_like(self.refills))  # checkpoints from before it
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def code_dim(self) -> int:
        """``[one-hot type | parameters | (amplitude) | length fraction]`` or ``[path weights | length fraction]``."""
        if self.code == "path":
            return self.num_basis * self.action_dim + 1
        return self.num_primitives + self.parameter_dim + (self.log_amplitude_scale is not None) + 1

    @property
    def scale(self) -> torch.Tensor:
        """σ, the action noise shared by every dim, step and type (homoscedastic)."""
        return self.log_scale.exp().clamp_min(self.floor)

    def segment_statistics(self, windows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The data's sums over each candidate's steps (no gradient: they hold no parameters).

        ``windows [N, horizon, D]`` holds a_{i+j} for N option starts (zero past a row's end).
        Returns, with the lengths first (the layout of the batched products that use them):
        ``energy`` Σ_j |a_j|² ``[nL, N]``, ``projected`` Σ_j Ψ_L[j] a_j ``[nL, N, num_basis·D]`` and
        ``gram`` Σ_j Ψ_L[j] Ψ_L[j]ᵀ ``[nL, num_basis, num_basis]``.
        """
        N, H, D = windows.shape
        nL, J = self.basis.shape[0], self.num_basis
        with torch.no_grad():
            scaled = windows / self.unit
            energy = scaled.pow(2).sum(-1).cumsum(-1)[:, self.min_length - 1 :].T  # Σ_{j<L} for each L
            by_step = scaled.transpose(0, 1).reshape(H, N * D)
            projected = (self.basis.transpose(1, 2).reshape(nL * J, H) @ by_step).view(nL, J, N, D)
            return {
                "energy": energy.contiguous(),
                "projected": projected.transpose(1, 2).reshape(nL, N, J * D),
                "gram": self.basis.transpose(1, 2) @ self.basis,
            }

    def segment_evidence(self, windows: torch.Tensor, start: torch.Tensor,
                         mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """log p(a_{i:i+L} | s_i, L) of every candidate, types and parameters summed out exactly.

        ``windows [B, T, horizon, D]`` (a_{i+j}, zero past a row's end), ``start [B, T, D]`` (s_i),
        ``mask [B, T]`` (optional): the valid steps; starts outside it (padding, where no option
        can begin) are not scored and read 0. Returns ``evidence [B, T, nL]`` (including
        log p(type)), ``type_log_posterior [B, T, nL, K]``, and what :meth:`codes` reads any
        candidate's code from (the detached whitened projections and factors, per scored start).

        With M = σ² I + Aᵀ (G ⊗ I) A = C Cᵀ per (length, type) and the residual r = a − Ψ c, the
        explained energy rᵀ Ψ A M⁻¹ Aᵀ Ψᵀ r is |C⁻¹ Aᵀ Ψᵀ r|²: the whitened projection
        Wᵀ(Ψᵀ a) − (G W)ᵀ c with W = A C⁻ᵀ: batched matrix products per length over all scored starts.
        """
        B, T = start.shape[:2]
        if mask is None:
            scored = torch.arange(B * T, device=start.device)
            windows, start = windows.reshape(B * T, *windows.shape[2:]), start.reshape(B * T, -1)
        else:
            scored = mask.flatten().nonzero().squeeze(-1)
            windows, start = windows[mask], start[mask]
        stats = self.segment_statistics(windows)
        K, Z, D, J = self.num_primitives, self.parameter_dim, self.action_dim, self.num_basis
        energy, projected, gram = stats["energy"], stats["projected"], stats["gram"]
        nL, BT = energy.shape  # BT: the scored starts
        variance = self.scale.pow(2)
        spans = self.spans  # A_k [K, J, D, Z]
        gram_spans = torch.einsum("ljm,kmdz->lkjdz", gram, spans)
        # M per (length, type): tiny, so factorised in float64 for accuracy
        eye = torch.eye(Z, dtype=torch.float64, device=spans.device)
        precision = torch.einsum("kjdz,lkjdy->lkzy", spans, gram_spans).double() + variance.double() * eye
        chol = torch.linalg.cholesky(precision)
        logdet = (2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)).to(spans.dtype)  # [nL, K]
        whiten = torch.linalg.solve_triangular(chol, eye.expand_as(chol), upper=False).to(spans.dtype)  # C⁻¹
        w = torch.einsum("kjdz,lkyz->ljdky", spans, whiten).reshape(nL, J * D, K * Z)  # W = A C⁻ᵀ
        gram_w = torch.einsum("lkjdz,lkyz->lkjdy", gram_spans, whiten)  # G W
        # c_k(s) = V_k h(s) + b_k is affine in the MLP's last hidden layer h, so (G W)ᵀ c is
        # ((G W)ᵀ V_k) h + (G W)ᵀ b_k: accumulated per length onto Wᵀ(Ψᵀ a) in the same layout
        hidden = self.mean[:-1](start).view(BT, -1)
        last = self.mean[-1]
        gram_w = gram_w.flatten(2, 3)  # [nL, K, J·D, Z]
        # (the small factors carry the minus signs: the big products' backward passes stay one product each)
        minus_hidden = -torch.einsum("lkjy,kjh->lhky", gram_w, last.weight.view(K, J * D, -1)).reshape(nL, -1, K * Z)
        minus_bias = -torch.einsum("lkjy,kj->lky", gram_w, last.bias.view(K, J * D)).reshape(nL, 1, K * Z)
        if self.log_amplitude_scale is None:
            whitened = torch.bmm(projected, w).baddbmm_(hidden.expand(nL, BT, -1), minus_hidden)
            whitened = whitened.add_(minus_bias).view(nL, BT, K, Z)
            explained = _squared_norm(whitened)  # [nL, BT, K]
        else:  # the mean's whitened projection (G W)ᵀ c is needed on its own for the amplitude
            minus_mean_w = torch.baddbmm(minus_bias, hidden.expand(nL, BT, -1), minus_hidden).view(nL, BT, K, Z)
            whitened = torch.bmm(projected, w).view(nL, BT, K, Z).add_(minus_mean_w)
            explained, mean_explained, mean_cross = _PairProducts.apply(whitened, minus_mean_w)
        mean = last(hidden).view(BT, K, J * D)  # c_k(s_i)
        cross = torch.einsum("bkj,lbj->lbk", mean, projected)
        outer = torch.bmm(mean.view(BT * K, J, D), mean.view(BT * K, J, D).transpose(1, 2))
        quadratic = (outer.view(BT * K, J * J) @ gram.view(nL, J * J).T).view(BT, K, nL).permute(2, 0, 1)
        residual_energy = energy.unsqueeze(-1) - 2 * cross + quadratic  # |a − Ψ c|² [nL, BT, K]
        values = (torch.arange(self.min_length, self.horizon + 1, device=spans.device) * D).to(variance.dtype)
        values = values.view(nL, 1, 1)
        unexplained = (residual_energy - explained).clamp_min(0.0)  # σ² rᵀ Σ⁻¹ r with α = 1
        amplitude = None
        if self.log_amplitude_scale is not None:  # α = 1 + δ, δ ~ N(0, τ²): one more Gaussian integral
            tau2 = self.log_amplitude_scale.mul(2).exp()  # [K]
            mean_unexplained = (quadratic - mean_explained).clamp_min(0.0)  # σ² (Ψc)ᵀ Σ⁻¹ Ψc
            mean_residual = (cross - quadratic) + mean_cross  # σ² (Ψc)ᵀ Σ⁻¹ r
            precision = mean_unexplained + variance / tau2
            shift = mean_residual / precision  # δ's posterior mean
            unexplained = (unexplained - mean_residual * shift).clamp_min(0.0)
            logdet = logdet.unsqueeze(1) + torch.log1p(tau2 * mean_unexplained / variance)
            amplitude = (shift.detach(), minus_mean_w.detach())  # z's posterior mean moves by δ (GW)ᵀc
        else:
            logdet = logdet.unsqueeze(1)
        log_evidence = -0.5 * (unexplained / variance
                               + (values - Z) * variance.log() + logdet + values * math.log(2 * math.pi)
                               + 2 * values / D * self.unit.log().sum())
        joint = torch.log_softmax(self.type_logits, 0) + log_evidence.transpose(0, 1)  # [BT, nL, K]
        evidence = torch.logsumexp(joint, -1)
        type_log_posterior = joint - evidence.unsqueeze(-1)
        if self.training and self.type_mixing > 0:  # same value; gradient shared (1 − ε)·posterior + ε/K
            share = type_log_posterior.detach().exp() * (1 - self.type_mixing) + self.type_mixing / K
            evidence = evidence.detach() + (share * (joint - joint.detach())).sum(-1)
        position = torch.zeros(B * T, dtype=torch.long, device=scored.device)
        position[scored] = torch.arange(BT, device=scored.device)

        def unpack(per_start: torch.Tensor) -> torch.Tensor:  # scored starts → [B, T, ...], 0 elsewhere
            rest = per_start.shape[1:]
            if BT == B * T:
                return per_start.view(B, T, *rest)
            return per_start.new_zeros(B * T, *rest).index_copy(0, scored, per_start).view(B, T, *rest)

        parts = {"evidence": unpack(evidence), "type_log_posterior": unpack(type_log_posterior),
                 "whitened": whitened.detach(), "whiten": whiten.detach(), "position": position.view(B, T),
                 "mean": mean.detach()}
        if amplitude is not None:
            parts["amplitude_shift"], parts["mean_whitened"] = amplitude  # δ [nL, BT, K], −(GW)ᵀc [nL, BT, K, Z]
        return parts

    @torch.no_grad()
    def types(self, parts: dict[str, torch.Tensor], index: torch.Tensor) -> torch.Tensor:
        """The MAP primitive type ``[B, T, n]`` of the candidates ``index [B, T, n]`` (length indices)."""
        log_posterior = parts["type_log_posterior"]
        return log_posterior.gather(2, index.unsqueeze(-1).expand(-1, -1, -1, log_posterior.shape[-1])).argmax(-1)

    @torch.no_grad()
    def codes(self, parts: dict[str, torch.Tensor], index: torch.Tensor) -> torch.Tensor:
        """The codes ``[B, T, n, code_dim]`` of the candidates ``index [B, T, n]`` (each start's
        length index, e.g. the MAP option's, or every length), for the MAP type: its parameters'
        posterior mean M⁻¹ Aᵀ Ψᵀ r = C⁻ᵀ (the whitened projection), as such or as the path's weights,
        and the length fraction. ``parts`` is :meth:`segment_evidence`'s output; computed only where
        asked, since η and the rollouts read one option per start, not all ``nL`` candidates. Starts
        that were not scored (outside the mask) get arbitrary codes."""
        whitened, whiten = parts["whitened"], parts["whiten"]
        K, Z, scored = self.num_primitives, self.parameter_dim, whitened.shape[1]
        best = self.types(parts, index)  # [B, T, n]
        at = parts["position"].unsqueeze(-1).expand_as(index)  # each start's row among the scored ones
        candidate = ((index * scored + at) * K + best).flatten()
        projection = whitened.reshape(-1, Z)[candidate]
        amplitude = None
        if "amplitude_shift" in parts:  # E[α] = 1 + δ, and z's posterior mean given it
            shift = parts["amplitude_shift"].reshape(-1)[candidate]
            projection = projection + shift.unsqueeze(-1) * parts["mean_whitened"].reshape(-1, Z)[candidate]
            amplitude = (1.0 + shift).view(*index.shape, 1)
        unwhiten = whiten.reshape(-1, Z, Z)[(index * K + best).flatten()]
        parameters = torch.einsum("ny,nyz->nz", projection, unwhiten).view(*index.shape, Z)
        fraction = ((index + self.min_length).to(parameters.dtype) / self.horizon).unsqueeze(-1)
        if self.code == "path":
            mean = parts["mean"].view(scored * K, -1)[(at * K + best).flatten()].view(*index.shape, -1)
            if amplitude is not None:
                mean = mean * amplitude
            spans = self.spans.flatten(1, 2)[best]  # [B, T, n, num_basis · D, Z]
            return torch.cat([mean + torch.einsum("...jz,...z->...j", spans, parameters), fraction], -1)
        entries = [nn.functional.one_hot(best, K).to(parameters.dtype), parameters]
        return torch.cat(entries + ([amplitude] if amplitude is not None else []) + [fraction], -1)

    def planned_length(self, code: torch.Tensor) -> torch.Tensor:
        """The option length ``[...]`` (int64) a code plays: its rounded length fraction, within the bounds."""
        return (code[..., -1] * self.horizon).round().long().clamp(self.min_length, self.horizon)

    def forward(self, code: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Mean actions ``[..., horizon, D]`` of options with codes ``code`` from states ``start``
        (zero past each option's length): the path's weights are the code's own (``code="path"``) or
        its type's mean motion plus its parameters' span, the type the code's largest type entry;
        the length is its rounded fraction (a code regressed by η need not be exactly one-hot)."""
        K, Z, J, D = self.num_primitives, self.parameter_dim, self.num_basis, self.action_dim
        if self.code == "path":
            weights = code[..., : J * D].unflatten(-1, (J, D))
        else:
            kind = code[..., :K].argmax(-1)
            parameters = code[..., K : K + Z]
            means = self.mean(start).unflatten(-1, (K, J, D))
            means = means.gather(-3, kind[..., None, None, None].expand(*kind.shape, 1, J, D)).squeeze(-3)
            if self.log_amplitude_scale is not None:
                means = means * code[..., K + Z, None, None]
            weights = means + torch.einsum("...jdz,...z->...jd", self.spans[kind], parameters)
        basis = self.basis[self.planned_length(code) - self.min_length]  # [..., horizon, num_basis]
        return torch.einsum("...kj,...jd->...kd", basis, weights) * self.unit
