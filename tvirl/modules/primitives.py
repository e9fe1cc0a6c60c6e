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
that every type keeps learning until the types have split the skills between them.

A MAP option is summarised by its **code** ``[one-hot type (K) | z's posterior mean (Z) | L / L_max]``,
which is what η clones and what :meth:`PrimitiveMixture.forward` plays back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from tvirl.modules._common import action_units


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
    ) -> None:
        super().__init__()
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
        self.register_buffer("basis", phase_basis(min_length, max_length, self.degree, self.harmonics))
        self.floor = float(floor)
        self.type_mixing = 0.0  # ε: the share of every option's gradient spread evenly over the types

    @property
    def code_dim(self) -> int:
        """``[one-hot type | parameters | length fraction]``."""
        return self.num_primitives + self.parameter_dim + 1

    @property
    def scale(self) -> torch.Tensor:
        """σ, the action noise shared by every dim, step and type (homoscedastic)."""
        return self.log_scale.exp().clamp_min(self.floor)

    def segment_statistics(self, windows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The data's sums over each candidate's steps (no gradient: they hold no parameters).

        ``windows [B, T, horizon, D]`` holds a_{i+j} (zero past a row's end). Returns ``energy``
        Σ_j |a_j|² ``[B, T, nL]``, ``projected`` Σ_j Ψ_L[j] a_j ``[B, T, nL, num_basis, D]`` and
        ``gram`` Σ_j Ψ_L[j] Ψ_L[j]ᵀ ``[nL, num_basis, num_basis]``.
        """
        lengths = torch.arange(self.min_length, self.horizon + 1, device=windows.device)
        upto = (torch.arange(self.horizon, device=windows.device) < lengths[:, None]).to(windows.dtype)
        with torch.no_grad():
            windows = windows / self.unit
            return {
                "energy": torch.einsum("lk,btkd->btl", upto, windows.pow(2)),
                "projected": torch.einsum("lkj,btkd->btljd", self.basis, windows),
                "gram": torch.einsum("lkj,lkm->ljm", self.basis, self.basis),
            }

    def segment_evidence(self, windows: torch.Tensor, start: torch.Tensor) -> dict[str, torch.Tensor]:
        """log p(a_{i:i+L} | s_i, L) of every candidate, types and parameters summed out exactly.

        ``windows [B, T, horizon, D]`` (a_{i+j}, zero past a row's end), ``start [B, T, D]`` (s_i).
        Returns ``evidence [B, T, nL]`` (including log p(type)), ``type_log_posterior
        [B, T, nL, K]`` and ``code [B, T, nL, code_dim]`` (the MAP type, its parameters'
        posterior mean and the length fraction).
        """
        stats = self.segment_statistics(windows)
        B, T, nL = stats["energy"].shape
        K, Z, D = self.num_primitives, self.parameter_dim, self.action_dim
        variance = self.scale.pow(2)
        gram, projected = stats["gram"], stats["projected"]
        mean = self.mean(start).view(B, T, K, self.num_basis, D)  # c_k(s_i)
        spans = self.spans
        gram_spans = torch.einsum("ljm,kmdz->lkjdz", gram, spans)
        # M = σ² I + Aᵀ (G ⊗ I) A per (length, type): tiny, so solved in float64 for accuracy
        precision = torch.einsum("kjdz,lkjdy->lkzy", spans, gram_spans).double() + variance.double() * torch.eye(
            Z, dtype=torch.float64, device=spans.device)
        inverse, logdet = torch.linalg.inv(precision).to(spans.dtype), torch.logdet(precision).to(spans.dtype)
        # residual statistics after the type's mean motion: r = a − Ψ c
        projection = torch.einsum("kjdz,btljd->btlkz", spans, projected) - torch.einsum(
            "lkjdz,btkjd->btlkz", gram_spans, mean)
        mean_outer = torch.einsum("btkjd,btkmd->btkjm", mean, mean)
        residual_energy = (stats["energy"].unsqueeze(-1) - 2 * torch.einsum("btkjd,btljd->btlk", mean, projected)
                           + torch.einsum("ljm,btkjm->btlk", gram, mean_outer))
        explained = torch.einsum("btlkz,lkzy,btlky->btlk", projection, inverse, projection)
        values = (torch.arange(self.min_length, self.horizon + 1, device=spans.device) * D).to(variance.dtype)
        values = values.view(1, 1, nL, 1)
        log_evidence = -0.5 * ((residual_energy - explained).clamp_min(0.0) / variance
                               + (values - Z) * variance.log() + logdet + values * math.log(2 * math.pi)
                               + 2 * values / D * self.unit.log().sum())
        joint = torch.log_softmax(self.type_logits, 0) + log_evidence
        evidence = torch.logsumexp(joint, -1)
        type_log_posterior = joint - evidence.unsqueeze(-1)
        if self.training and self.type_mixing > 0:  # same value; gradient shared (1 − ε)·posterior + ε/K
            share = type_log_posterior.detach().exp() * (1 - self.type_mixing) + self.type_mixing / K
            evidence = evidence.detach() + (share * (joint - joint.detach())).sum(-1)
        with torch.no_grad():
            best = type_log_posterior.argmax(-1)
            parameters = torch.einsum("lkzy,btlky->btlkz", inverse, projection)
            parameters = parameters.gather(3, best[..., None, None].expand(-1, -1, -1, 1, Z)).squeeze(3)
            fraction = (values / D / self.horizon).expand(B, T, nL, 1)
            code = torch.cat([nn.functional.one_hot(best, K).to(parameters.dtype), parameters, fraction], -1)
        return {"evidence": evidence, "type_log_posterior": type_log_posterior, "code": code}

    def planned_length(self, code: torch.Tensor) -> torch.Tensor:
        """The option length ``[...]`` (int64) a code plays: its rounded length fraction, within the bounds."""
        return (code[..., -1] * self.horizon).round().long().clamp(self.min_length, self.horizon)

    def forward(self, code: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Mean actions ``[..., horizon, D]`` of options with codes ``code`` from states ``start``
        (zero past each option's length): the type is the code's largest type entry, the length
        its rounded fraction (a code regressed by η need not be exactly one-hot)."""
        K, Z = self.num_primitives, self.parameter_dim
        kind = code[..., :K].argmax(-1)
        parameters = code[..., K : K + Z]
        length = self.planned_length(code)
        means = self.mean(start).unflatten(-1, (K, self.num_basis, self.action_dim))
        means = means.gather(-3, kind[..., None, None, None].expand(*kind.shape, 1, self.num_basis, self.action_dim))
        spans = self.spans[kind]  # [..., num_basis, D, Z]
        weights = means.squeeze(-3) + torch.einsum("...jdz,...z->...jd", spans, parameters)
        basis = self.basis[length - self.min_length]  # [..., horizon, num_basis]
        return torch.einsum("...kj,...jd->...kd", basis, weights) * self.unit
