"""Flat DMP and H-DMP baselines against the DMP equations and signals with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tvirl.baselines.base import (
    Reconstruction,
    ReconstructionBaseline,
    reconstruct_all,
    reconstruction_mse,
    score_methods,
)
from tvirl.baselines.dmp import DMP, DMPParameters, FlatDMP
from tvirl.baselines.hdmp import HierarchicalDMP, find_changepoints
from tvirl.eval.segmentation import (
    aggregate_boundary_scores,
    boundary_scores,
    cluster_scores,
    cluster_segments,
)


def min_jerk(start: np.ndarray, goal: np.ndarray, n_steps: int) -> np.ndarray:
    """Rest-to-rest minimum-jerk curve [n_steps, D]."""
    t = np.linspace(0.0, 1.0, n_steps)[:, None]
    return start + (goal - start) * (10 * t**3 - 15 * t**4 + 6 * t**5)


def piecewise_min_jerk(rng: np.random.Generator, lengths, dim: int = 3):
    """Chained min-jerk reaches through random via points; returns (states, true starts)."""
    points = rng.normal(size=(len(lengths) + 1, dim))
    parts = [min_jerk(points[k], points[k + 1], n + 1)[:-1] for k, n in enumerate(lengths)]
    states = np.concatenate(parts + [points[-1:]])
    return states, np.cumsum(lengths)[:-1]


def piecewise_linear(rng: np.random.Generator, lengths, dim: int = 3):
    """Constant-velocity segments with a new random velocity at each true start."""
    vel = np.concatenate([np.repeat(rng.normal(size=(1, dim)), n, 0) for n in lengths]) * 0.1
    states = np.concatenate([np.zeros((1, dim)), np.cumsum(vel, axis=0)])
    return states, np.cumsum(lengths)[:-1]


def integrate_dmp_ode(
    dmp: DMP, p: DMPParameters, t_eval: np.ndarray, tau: float = 1.0
) -> np.ndarray:
    """Reference solution of the DMP equations for item 0 with an adaptive ODE solver."""

    def rhs(t, x):
        y, v = np.split(x, 2)
        s = dmp.phase(t, tau)
        f = dmp.features(np.array([s]))[0] @ p.weights[0].T
        g, y0 = p.goal[0], p.y0[0]
        return (
            np.concatenate([v, dmp.K * (g - y) - dmp.D * v - dmp.K * (g - y0) * s + dmp.K * f])
            / tau
        )

    x0 = np.concatenate([p.y0[0], p.v0[0]])
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), x0, t_eval=t_eval, rtol=1e-10, atol=1e-12)
    return sol.y[: p.y0.shape[1]].T


MJ = min_jerk(np.array([0.0, 1.0, -2.0]), np.array([1.0, 1.0, 0.5]), 100)
MJ_RANGE = np.maximum(np.ptp(MJ, axis=0), 1e-12)


# ------------------------------------------------------------------------------- DMP
@pytest.mark.parametrize("regression, tol", [("ls", 0.005), ("lwr", 0.03)])
def test_dmp_reproduces_minimum_jerk_and_reaches_goal(regression, tol):
    dmp = DMP(regression=regression)
    rec = dmp.rollout(dmp.fit([MJ]))[0]
    assert rec.shape == MJ.shape
    # max abs error below `tol` of each dim's range (0.5% for least squares, 3% for LWR);
    # the constant dim 1 (range 0) is reproduced to round-off
    assert np.all(np.abs(rec - MJ)[:, [0, 2]].max(axis=0) / MJ_RANGE[[0, 2]] < tol)
    assert np.abs(rec[:, 1] - 1.0).max() < 1e-9
    assert np.all(np.abs(rec[-1] - MJ[-1]) < tol * MJ_RANGE)


def test_dmp_converges_to_goal_after_the_demonstration():
    dmp = DMP()
    params = dmp.fit([MJ])
    long = dmp.rollout(params, n_steps=4 * 99 + 1, duration=4.0)[0]
    np.testing.assert_allclose(long[-1], MJ[-1], atol=1e-6)
    assert np.abs(np.diff(long[-10:], axis=0)).max() < 1e-7  # at rest


def test_zero_weights_give_zero_forcing_and_a_critically_damped_spring():
    dmp = DMP()
    s = dmp.phase(np.linspace(0, 1, 50))[None]
    assert np.all(dmp.forcing(np.zeros((1, 3, dmp.n_basis)), s) == 0.0)
    # start at the goal with a velocity: only the spring-damper acts (the s-term vanishes),
    # whose exact solution is y = g + v0 t exp(-sqrt(K) t)
    g, v0 = np.array([0.3, -1.0]), np.array([2.0, -0.5])
    params = DMPParameters(
        y0=g[None],
        v0=v0[None],
        goal=g[None],
        weights=np.zeros((1, 2, dmp.n_basis)),
        n_steps=np.array([80]),
    )
    t = np.linspace(0.0, 1.0, 80)[:, None]
    exact = g + v0 * t * np.exp(-np.sqrt(dmp.K) * t)
    np.testing.assert_allclose(dmp.rollout(params)[0], exact, atol=1e-12)
    # from elsewhere, at rest: monotone convergence to the goal, no overshoot
    params = DMPParameters(
        y0=np.zeros((1, 2)),
        v0=np.zeros((1, 2)),
        goal=g[None],
        weights=np.zeros((1, 2, dmp.n_basis)),
        n_steps=np.array([500]),
    )
    y = dmp.rollout(params, duration=5.0)[0]  # s(5) = 2e-9: the s-term has decayed
    np.testing.assert_allclose(y[-1], g, atol=1e-6)
    assert np.all(np.diff(y, axis=0) * np.sign(g) >= -1e-12)


def test_rollout_solves_the_dmp_equations():
    dmp = DMP()
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 1.0, 100)
    wavy = np.stack(
        [np.sin(2 * np.pi * f * t + ph) for f, ph in rng.uniform(0.3, 2.0, (4, 2))], axis=1
    )
    params = dmp.fit([wavy])
    reference = integrate_dmp_ode(dmp, params, t)
    # first-order hold of the forcing term between samples: error well below 1% of the unit amplitude
    assert np.abs(dmp.rollout(params)[0] - reference).max() < 2e-3


def test_temporal_scaling_slows_the_same_curve_down():
    dmp = DMP()
    params = dmp.fit([MJ])
    normal = dmp.rollout(params)[0]
    slow = dmp.rollout(params, n_steps=2 * 99 + 1, tau=2.0)[0]
    assert slow.shape == (199, 3)
    assert np.all(np.abs(slow[::2] - normal).max(axis=0) < 1e-3 * MJ_RANGE)
    reference = integrate_dmp_ode(dmp, params, np.linspace(0.0, 2.0, 199), tau=2.0)
    assert np.abs(slow - reference).max() < 1e-3


def test_dmp_encodes_a_motion_that_returns_to_its_start():
    # goal == start: the (g - y0)-scaled original formulation could not encode this
    t = np.linspace(0.0, 1.0, 60)[:, None]
    loop = np.concatenate([np.sin(np.pi * t), 0.5 * np.sin(2 * np.pi * t)], axis=1)
    dmp = DMP()
    rec = dmp.rollout(dmp.fit([loop]))[0]
    assert np.abs(rec - loop).max() < 0.01


def test_batched_fit_over_lengths_matches_single_fits():
    rng = np.random.default_rng(2)
    trajs = [np.cumsum(rng.normal(size=(n, 4)), axis=0) for n in (30, 45, 30, 12)]
    dmp = DMP()
    batched = dmp.rollout(dmp.fit(trajs))
    for traj, rec in zip(trajs, batched):
        single = dmp.rollout(dmp.fit([traj]))[0]
        assert rec.shape == traj.shape
        np.testing.assert_allclose(rec, single, atol=1e-10)


def test_rollout_regression_interpolates_short_trajectories():
    # with no more free samples than weights the rollout fit passes through every state,
    # where the finite-difference fit ("ls") is off by percents of the range
    for n in (4, 7, 16):
        y = min_jerk(np.zeros(2), np.array([1.0, -2.0]), n)
        exact = DMP(regression="rollout")
        np.testing.assert_allclose(exact.rollout(exact.fit([y]))[0], y, atol=1e-5)  # ridge residual
    fd = DMP(regression="ls")
    assert np.abs(fd.rollout(fd.fit([y]))[0] - y).max() > 1e-3
    # on a long trajectory both are accurate, the rollout fit more so
    errors = {
        r: np.abs(DMP(regression=r).rollout(DMP(regression=r).fit([MJ]))[0] - MJ).max()
        for r in ("ls", "rollout")
    }
    assert errors["rollout"] < errors["ls"] < 0.005 * MJ_RANGE.max()


def test_dmp_rejects_too_short_trajectories():
    with pytest.raises(
        ValueError, match=r"trajectory 1: has shape \(2, 3\); a DMP needs \[T >= 3, 3\]"
    ):
        DMP().fit([np.zeros((5, 3)), np.zeros((2, 3))])
    with pytest.raises(ValueError, match="trajectory 1: has shape"):
        DMP().fit([np.zeros((5, 3)), np.zeros((5, 2))])


# ---------------------------------------------------------------- common interface
class StartStateHold(ReconstructionBaseline):
    """Predicts the start state at every step (a known-answer reference method)."""

    name = "hold"

    def reconstruct(self, trajectory):
        y = self._check_fitted(trajectory)
        return Reconstruction(states=np.repeat(y[:1], len(y), axis=0))


class DropsLastDim(StartStateHold):
    """Scores only some dims, as the authors' evaluation did for its baselines."""

    def reconstruct(self, trajectory):
        return Reconstruction(states=super().reconstruct(trajectory).states[:, :-1])


def test_reconstruction_mse_is_mean_over_time_and_dims():
    target = np.zeros((2, 2))
    pred = np.array([[1.0, 0.0], [2.0, 3.0]])
    assert reconstruction_mse(pred, target) == pytest.approx((1 + 4 + 9) / 4)
    with pytest.raises(ValueError, match="must match"):
        reconstruction_mse(pred[:, :1], target)


def test_score_methods_scores_every_method_on_the_same_trajectories():
    rng = np.random.default_rng(3)
    train = [rng.normal(size=(20, 3)) for _ in range(4)]
    test = [np.cumsum(rng.normal(size=(n, 3)), axis=0) for n in (15, 25)]
    methods = {"hold": StartStateHold().fit(train), "flat_dmp": FlatDMP().fit(train)}
    scores = score_methods(methods, test)
    assert set(scores) == {"hold", "flat_dmp"}
    for name in scores:
        assert scores[name].shape == (2,)
    expected = [np.mean((t - t[0]) ** 2) for t in test]
    np.testing.assert_allclose(scores["hold"], expected)
    assert np.all(scores["flat_dmp"] < scores["hold"])
    recs = reconstruct_all(methods, test)
    assert all(r.boundaries is None for r in recs["flat_dmp"])
    np.testing.assert_allclose(score_methods(methods, test, recs)["flat_dmp"], scores["flat_dmp"])
    with pytest.raises(AssertionError, match="same steps and dims"):
        score_methods({"bad": DropsLastDim().fit(train)}, test)


def test_interface_errors_name_the_problem():
    with pytest.raises(RuntimeError, match="before fit"):
        FlatDMP().reconstruct(MJ)
    method = FlatDMP().fit([MJ])
    with pytest.raises(ValueError, match="trajectory 0: has 2 state dims; expected 3"):
        method.reconstruct(MJ[:, :2])
    bad = MJ.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="step 7, dim 1"):
        method.reconstruct(bad)
    with pytest.raises(ValueError, match="train trajectory 1: has shape"):
        FlatDMP().fit([MJ, MJ[:, 0]])


def test_reconstruction_validates_boundaries():
    rec = Reconstruction(states=np.zeros((10, 2)), boundaries=[])
    assert rec.boundaries.dtype == np.int64 and rec.boundaries.size == 0
    with pytest.raises(ValueError, match="1-D integer array"):
        Reconstruction(states=np.zeros((10, 2)), boundaries=np.array([2.5]))
    Reconstruction(states=np.zeros((10, 2)), boundaries=[4], segment_codes=np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"expected \[2, C\]"):
        Reconstruction(states=np.zeros((10, 2)), boundaries=[4], segment_codes=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="needs boundaries"):
        Reconstruction(states=np.zeros((10, 2)), segment_codes=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="strictly increasing"):
        Reconstruction(states=np.zeros((10, 2)), boundaries=np.array([5, 3]))
    with pytest.raises(ValueError, match=r"\[1, 9\]"):
        Reconstruction(states=np.zeros((10, 2)), boundaries=np.array([0, 4]))


# ---------------------------------------------------------------------------- H-DMP
def _piecewise_set(make, seed: int, n: int = 12):
    rng = np.random.default_rng(seed)
    return [make(rng, rng.integers(12, 25, size=rng.integers(3, 6))) for _ in range(n)]


def test_hdmp_finds_the_changepoints_of_piecewise_minimum_jerk():
    data = _piecewise_set(piecewise_min_jerk, seed=4)
    hdmp = HierarchicalDMP(criterion="speed_minima").fit([s for s, _ in data])
    for states, true in data:
        found = hdmp.segment(states)
        assert found.shape == true.shape
        assert np.abs(found - true).max() <= 2
        assert boundary_scores(found, true, tolerance=2).f1 == 1.0


def test_acceleration_criterion_finds_velocity_changes():
    data = _piecewise_set(piecewise_linear, seed=5)
    hdmp = HierarchicalDMP(criterion="acceleration").fit([s for s, _ in data])
    for states, true in data:
        found = hdmp.segment(states)
        assert found.shape == true.shape and np.abs(found - true).max() <= 1


def test_acceleration_peaks_of_minimum_jerk_lie_inside_segments():
    # rest-to-rest reaches have zero acceleration at their ends, so the paper's
    # criterion fires at about 21% / 79% of each segment instead (why speed_minima exists)
    states = min_jerk(np.zeros(2), np.ones(2), 101)
    assert list(find_changepoints(states, "acceleration", min_segment_length=5)) == [21, 79]
    data = _piecewise_set(piecewise_min_jerk, seed=6)
    hdmp = HierarchicalDMP(criterion="acceleration").fit([s for s, _ in data])
    scores = [boundary_scores(hdmp.segment(s), true, tolerance=2) for s, true in data]
    assert aggregate_boundary_scores(scores).f1 < 0.5


def reach_sweep_speedup_reach(rng: np.random.Generator, dim: int = 3):
    """A min-jerk reach, a constant-velocity sweep, the same sweep 2.5x faster, a reach."""
    lengths = rng.integers(15, 25, size=4)
    states = [np.zeros(dim)]
    states += list(min_jerk(states[-1], rng.normal(size=dim), lengths[0] + 1)[1:])
    v = rng.normal(size=dim)
    v *= 0.05 / np.linalg.norm(v)
    states += [states[-1] + v * k for k in range(1, lengths[1] + 1)]
    states += [states[-1] + 2.5 * v * k for k in range(1, lengths[2] + 1)]
    states += list(min_jerk(states[-1], rng.normal(size=dim), lengths[3] + 1)[1:])
    return np.array(states), np.cumsum(lengths)[:-1]


def test_combined_criterion_finds_stops_and_velocity_jumps():
    data = _piecewise_set(lambda rng, _: reach_sweep_speedup_reach(rng), seed=10)
    f1 = {}
    for criterion in ("acceleration", "speed_minima", "combined"):
        hdmp = HierarchicalDMP(criterion=criterion).fit([s for s, _ in data])
        scores = [boundary_scores(hdmp.segment(s), true, tolerance=2) for s, true in data]
        f1[criterion] = aggregate_boundary_scores(scores).f1
    # the speed-up has no stop (speed minima miss it); the reaches have inner acceleration peaks
    assert f1["combined"] == 1.0
    assert f1["speed_minima"] < 0.85 and f1["acceleration"] < 1.0


def test_hdmp_reconstructs_multi_segment_signals_far_better_than_flat_dmp():
    rng = np.random.default_rng(7)
    data = [piecewise_min_jerk(rng, [15, 20, 12, 18, 16, 14]) for _ in range(8)]
    trajs = [s for s, _ in data]
    methods = {
        "flat": FlatDMP().fit(trajs),
        "hdmp": HierarchicalDMP(criterion="speed_minima").fit(trajs),
    }
    recs = reconstruct_all(methods, trajs)
    scores = score_methods(methods, trajs, recs)
    assert scores["hdmp"].mean() < 0.1 * scores["flat"].mean()
    single = methods["hdmp"].reconstruct(trajs[3])  # the batched path gives the same answer
    np.testing.assert_allclose(single.states, recs["hdmp"][3].states, atol=1e-10)
    np.testing.assert_array_equal(single.boundaries, recs["hdmp"][3].boundaries)
    for rec, (_, true) in zip(recs["hdmp"], data):
        assert rec.boundaries.shape == true.shape and np.abs(rec.boundaries - true).max() <= 1


def test_hdmp_without_changepoints_is_the_flat_dmp():
    hdmp = HierarchicalDMP(criterion="speed_minima").fit([MJ])
    rec = hdmp.reconstruct(MJ)
    assert rec.boundaries.size == 0
    np.testing.assert_allclose(rec.states, FlatDMP().fit([MJ]).reconstruct(MJ).states, atol=1e-12)
    assert hdmp.code_size(MJ) == FlatDMP().code_size(MJ)


@pytest.mark.parametrize("regression, end_tol", [("ls", 1e-2), ("rollout", 1e-5)])
def test_hdmp_segments_start_at_their_encoded_state(regression, end_tol):
    rng = np.random.default_rng(8)
    states, true = piecewise_min_jerk(rng, [15, 20, 12])
    hdmp = HierarchicalDMP(DMP(regression=regression), criterion="speed_minima").fit([states])
    rec = hdmp.reconstruct(states)
    np.testing.assert_array_equal(rec.boundaries, true)
    np.testing.assert_allclose(rec.states[[0, *true]], states[[0, *true]], atol=1e-12)
    # each segment ends at its goal, up to the DMP's fit error at the last sample
    ends = np.array([*true, len(states)]) - 1
    np.testing.assert_allclose(rec.states[ends], states[ends], atol=end_tol)


def test_hdmp_segment_codes_cluster_into_the_true_skills():
    rng = np.random.default_rng(9)
    skills = rng.normal(size=(3, 4))  # each skill: a rest-to-rest reach by a fixed displacement
    trajs, true_labels = [], []
    for _ in range(10):
        ids = rng.integers(0, 3, size=4)
        lengths = rng.integers(12, 25, size=4)
        points = np.cumsum(np.vstack([np.zeros(4), skills[ids]]), axis=0)
        parts = [min_jerk(points[k], points[k + 1], n + 1)[:-1] for k, n in enumerate(lengths)]
        trajs.append(np.concatenate(parts + [points[-1:]]))
        true_labels.append(np.append(np.repeat(ids, lengths), ids[-1]))
    recs = HierarchicalDMP(criterion="speed_minima").fit(trajs).reconstruct_many(trajs)
    for rec in recs:
        assert rec.segment_codes.shape == (rec.boundaries.size + 1, 4 * 15 + 4)
    pred = cluster_segments(
        [r.boundaries for r in recs], [r.segment_codes for r in recs], [len(t) for t in trajs], 3
    )
    scores = cluster_scores(pred, true_labels)
    assert scores.nmi > 0.95 and scores.ari > 0.95
