"""Discrete Dynamic Movement Primitives and the flat-DMP reconstruction baseline.

Formulation (Hoffmann et al. 2009, the variant given in Ijspeert et al. 2013, Sec. 2.1),
one DMP per state dimension, vectorised over dims and over trajectories::

    tau dv/dt = K (g - y) - D v - K (g - y0) s + K f(s)
    tau dy/dt = v
    tau ds/dt = -alpha_s s
    f(s)      = sum_i psi_i(s) w_i s / sum_i psi_i(s),   psi_i(s) = exp(-h_i (s - c_i)^2)

with K = alpha_z beta_z and D = alpha_z (critically damped for beta_z = alpha_z / 4). This
"modern" scaling keeps f in position units and does not multiply it by (g - y0), so a
dimension whose goal equals its start (a gripper that opens and closes again, a reach
that comes back) is still encoded, which the original (g - y0)-scaled form cannot do.

Time: a demonstration of T states spans t in [0, 1] (step 1 / (T - 1)); tau = 1 replays
it at its own speed, tau = 2 twice as slowly. A DMP encodes, per trajectory and dim, the
start y0, the demonstrated start velocity v0 (0 for a start at rest), the goal g = y_T and
``n_basis`` weights, fitted by regression on the forcing term that the demonstration's
finite-difference velocity and acceleration require. Integration uses the exact
discretisation of this linear system with the forcing term linear between samples
(first-order hold), so a rollout takes exactly one step per output state and a
temporally scaled rollout is the same curve, not a coarser approximation of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.linalg import expm

from tvirl.baselines.base import Reconstruction, ReconstructionBaseline

__all__ = ["DMP", "DMPParameters", "FlatDMP"]


@dataclass(frozen=True)
class DMPParameters:
    """Encodings of B trajectories: start, start velocity, goal [B, D]; weights [B, D, N]."""

    y0: np.ndarray
    v0: np.ndarray
    goal: np.ndarray
    weights: np.ndarray
    n_steps: np.ndarray  # [B] length of each demonstration

    def __len__(self) -> int:
        return int(self.y0.shape[0])


class DMP:
    """Fits and integrates discrete DMPs (see the module docstring for the equations).

    Args:
        n_basis: Gaussian basis functions per dim (15, as in the TVI paper's baseline).
        alpha_z: damping D; the stiffness is K = alpha_z * beta_z.
        beta_z: defaults to alpha_z / 4 (critical damping).
        alpha_s: decay of the canonical system; s(1) = exp(-alpha_s) at the demo's end.
        regression: how the weights are fitted. "ls": ridge least squares of f on the
            forcing term that the finite-difference velocity/acceleration require (the
            textbook fit); "lwr": Schaal's locally weighted regression of the same target,
            one weight per basis (Ijspeert et al. 2013); "rollout": least squares of the
            rollout itself on the demonstrated states (it is affine in the weights), which
            removes the finite-difference error on short or coarsely sampled trajectories.
        ridge: ridge strength of "ls", relative to the mean diagonal of the normal matrix.
    """

    def __init__(
        self,
        n_basis: int = 15,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_s: float = 4.0,
        regression: Literal["ls", "lwr", "rollout"] = "ls",
        ridge: float = 1e-8,
    ) -> None:
        if n_basis < 1:
            raise ValueError(f"n_basis must be >= 1; got {n_basis}")
        if regression not in ("ls", "lwr", "rollout"):
            raise ValueError(f"regression must be 'ls', 'lwr' or 'rollout'; got {regression!r}")
        self.n_basis = n_basis
        self.alpha_z = float(alpha_z)
        self.beta_z = float(alpha_z / 4.0 if beta_z is None else beta_z)
        self.alpha_s = float(alpha_s)
        self.regression = regression
        self.ridge = float(ridge)
        self.K = self.alpha_z * self.beta_z
        self.D = self.alpha_z
        # centres equally spaced in time, widths so that neighbours overlap at exp(-1)
        self.centers = np.exp(-self.alpha_s * np.linspace(0.0, 1.0, n_basis))
        gaps = np.abs(np.diff(self.centers))
        gaps = np.append(gaps, gaps[-1]) if n_basis > 1 else np.array([1.0])
        self.widths = 1.0 / gaps**2

    # ----------------------------------------------------------------- basis and forcing
    def basis(self, s: np.ndarray) -> np.ndarray:
        """Normalised basis psi_i(s) / sum_j psi_j(s), shape [..., N] (stable softmax)."""
        logits = -self.widths * (np.asarray(s)[..., None] - self.centers) ** 2
        logits -= logits.max(axis=-1, keepdims=True)
        psi = np.exp(logits)
        return psi / psi.sum(axis=-1, keepdims=True)

    def features(self, s: np.ndarray) -> np.ndarray:
        """Regressors of f: the normalised basis times s, shape [..., N]."""
        s = np.asarray(s)
        return self.basis(s) * s[..., None]

    def forcing(self, weights: np.ndarray, s: np.ndarray) -> np.ndarray:
        """f(s) for weights [B, D, N] at phases s [B, T]: shape [B, T, D]."""
        return np.einsum("btn,bdn->btd", self.features(s), weights)

    def phase(self, t: np.ndarray, tau: float = 1.0) -> np.ndarray:
        """The canonical system's closed-form solution s(t) = exp(-alpha_s t / tau)."""
        return np.exp(-self.alpha_s * np.asarray(t) / tau)

    # ----------------------------------------------------------------------- fitting
    def fit(self, trajectories: Sequence[np.ndarray]) -> DMPParameters:
        """Encode each [T, D] trajectory (T >= 3, same D); returns B = len(trajectories)."""
        trajs = [np.asarray(t, dtype=np.float64) for t in trajectories]
        if not trajs:
            raise ValueError("DMP.fit needs at least one [T, D] trajectory")
        dim = trajs[0].shape[-1]
        for i, t in enumerate(trajs):
            if t.ndim != 2 or t.shape[1] != dim or t.shape[0] < 3:
                raise ValueError(
                    f"trajectory {i}: has shape {t.shape}; a DMP needs [T >= 3, {dim}] states"
                )
        n = len(trajs)
        y0, v0, goal = (np.empty((n, dim)) for _ in range(3))
        weights = np.empty((n, dim, self.n_basis))
        lengths = np.array([t.shape[0] for t in trajs])
        for length in np.unique(lengths):  # same-length items share their regressors
            idx = np.flatnonzero(lengths == length)
            Y = np.stack([trajs[i] for i in idx])  # [B, L, D]
            dt = 1.0 / (length - 1)
            Yd = np.gradient(Y, dt, axis=1, edge_order=2)
            y0[idx], v0[idx], goal[idx] = Y[:, 0], Yd[:, 0], Y[:, -1]
            if self.regression == "rollout":
                weights[idx] = self._fit_rollout(Y, Yd[:, 0])
                continue
            Ydd = np.empty_like(Y)
            Ydd[:, 1:-1] = (Y[:, 2:] - 2.0 * Y[:, 1:-1] + Y[:, :-2]) / dt**2
            Ydd[:, 0], Ydd[:, -1] = Ydd[:, 1], Ydd[:, -2]
            s = self.phase(np.arange(length) * dt)
            g, start = Y[:, -1:], Y[:, :1]
            target = (Ydd - self.K * (g - Y) + self.D * Yd) / self.K + (g - start) * s[:, None]
            if self.regression == "ls":
                weights[idx] = self._least_squares(self.features(s), target)
            else:
                psi = np.exp(-self.widths * (s[:, None] - self.centers) ** 2)  # [L, N]
                num = np.einsum("ln,l,bld->bdn", psi, s, target)
                weights[idx] = num / np.maximum(psi.T @ (s**2), 1e-300)
        return DMPParameters(y0=y0, v0=v0, goal=goal, weights=weights, n_steps=lengths)

    def _least_squares(self, X: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Ridge solution W [B, D, N] of X [L, N] @ W[b].T ~ target [B, L, D]."""
        gram = X.T @ X
        gram += self.ridge * np.trace(gram) / self.n_basis * np.eye(self.n_basis)
        rhs = np.einsum("ln,bld->bnd", X, target)
        return np.linalg.solve(gram, rhs).transpose(0, 2, 1)

    def _fit_rollout(self, Y: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """Weights whose rollout is closest to the states Y [B, L, D] (least squares).

        The rollout is affine in the weights and its response to weight i is the same for
        every dim and item of this length, so one rollout of N unit-weight DMPs gives it.
        """
        B, L, dim = Y.shape
        n = np.full(B, L)
        free = DMPParameters(
            y0=Y[:, 0], v0=v0, goal=Y[:, -1], weights=np.zeros((B, dim, self.n_basis)), n_steps=n
        )
        zeros = np.zeros((self.n_basis, 1))
        unit = DMPParameters(
            y0=zeros,
            v0=zeros,
            goal=zeros,
            weights=np.eye(self.n_basis)[:, None, :],
            n_steps=np.full(self.n_basis, L),
        )
        response = np.stack(self.rollout(unit))[:, :, 0].T  # [L, N]
        return self._least_squares(response, Y - np.stack(self.rollout(free)))

    # ------------------------------------------------------------------- integration
    def _transition(self, dt: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact first-order-hold discretisation for steps dt [B]: Phi [B,2,2], G1, G2 [B,2].

        x = (y, v) obeys dx/dt = A x + b u with u = K g - K (g - y0) s + K f(s); with u linear
        over a step, x_{k+1} = Phi x_k + G1 u_k + G2 (u_{k+1} - u_k).
        """
        M = np.zeros((dt.shape[0], 4, 4))
        M[:, 0, 1] = 1.0 / tau
        M[:, 1, 0] = -self.K / tau
        M[:, 1, 1] = -self.D / tau
        M[:, 1, 2] = 1.0 / tau
        M[:, 2, 3] = 1.0
        E = expm(M * dt[:, None, None])
        return E[:, :2, :2], E[:, :2, 2], E[:, :2, 3] / dt[:, None]

    def rollout(
        self,
        params: DMPParameters,
        n_steps: int | np.ndarray | None = None,
        tau: float = 1.0,
        duration: float | None = None,
    ) -> list[np.ndarray]:
        """Integrate each DMP from its start; returns B arrays [n_steps_b, D].

        ``n_steps`` states are produced per item (default: its demonstration length) over
        t in [0, duration] (default: tau). With tau = k and k-times as many steps the
        rollout is the demonstration slowed down k times.
        """
        B = len(params)
        steps = params.n_steps if n_steps is None else np.broadcast_to(np.asarray(n_steps), (B,))
        steps = np.asarray(steps, dtype=np.int64)
        if steps.min() < 2:
            raise ValueError(f"a rollout needs at least 2 steps; got {steps.min()}")
        duration = tau if duration is None else duration
        dt = duration / (steps - 1.0)
        t_max = int(steps.max())
        t = np.arange(t_max)[None, :] * dt[:, None]  # [B, T]
        s = self.phase(t, tau)
        g, start = params.goal[:, None], params.y0[:, None]
        u = self.K * (g - (g - start) * s[..., None] + self.forcing(params.weights, s))
        phi, g1, g2 = self._transition(dt, tau)
        drive = (
            g1[:, None, None, :] * u[:, :-1, :, None]
            + g2[:, None, None, :] * (u[:, 1:] - u[:, :-1])[..., None]
        )  # [B, T-1, D, 2]
        x = np.stack([params.y0, params.v0], axis=-1)  # [B, D, 2]
        out = np.empty((B, t_max, params.y0.shape[1]))
        out[:, 0] = params.y0
        for k in range(t_max - 1):
            x = np.einsum("bij,bdj->bdi", phi, x) + drive[:, k]
            out[:, k + 1] = x[..., 0]
        return [out[b, : steps[b]] for b in range(B)]


class FlatDMP(ReconstructionBaseline):
    """One DMP per trajectory and dim, encoding the whole trajectory (the paper's flat DMP).

    There is nothing to learn across trajectories: :meth:`fit` only records the state dim;
    each held-out trajectory is encoded by its own start velocity, goal and weights.
    """

    name = "flat_dmp"
    min_length = 3

    def __init__(self, dmp: DMP | None = None) -> None:
        self.dmp = dmp if dmp is not None else DMP()

    def code_size(self, trajectory: np.ndarray) -> int:
        """Numbers the method encodes per trajectory beyond its start state."""
        return int(trajectory.shape[1]) * (self.dmp.n_basis + 2)

    def reconstruct(self, trajectory: np.ndarray) -> Reconstruction:
        return self.reconstruct_many([trajectory])[0]

    def reconstruct_many(self, trajectories: Sequence[np.ndarray]) -> list[Reconstruction]:
        trajs = [self._check_fitted(t, i) for i, t in enumerate(trajectories)]
        states = self.dmp.rollout(self.dmp.fit(trajs))
        return [Reconstruction(states=s) for s in states]
