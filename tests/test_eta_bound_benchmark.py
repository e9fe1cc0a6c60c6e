"""benchmarks/eta_bound.py: the conditional-mean floor of an open-loop rollout on the synthetic
generator, against holding the start state."""

from __future__ import annotations

import numpy as np

from tvirl.data.synthetic import make_trajectory

PARAMS = {"skills_per_trajectory": [3, 5], "skill_duration": [12, 24], "state_dim": 8}


def test_continuations_start_from_the_given_state():
    start = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.5, 0.2, 1.0])
    states, ids = make_trajectory(np.random.default_rng(0), 8, 3, (12, 24), start=start)
    assert np.allclose(states[0], start) and len(states) == len(ids) and len(states) >= 37


def test_the_floor_is_below_holding_the_start_yet_far_from_zero(benchmark_script):
    bench = benchmark_script("eta_bound")
    rng = np.random.default_rng(1)
    scale = np.ones(8)
    floors, holds = [], []
    for i in range(3):
        trajectory, _ = make_trajectory(np.random.default_rng([0, i]), 8, 4, (12, 24))
        floor, hold, kept = bench.floor_of(trajectory.astype(np.float64), PARAMS, 16, 20_000, rng, scale)
        assert kept == 16  # continuations of the trajectory's own length were found
        floors.append(floor), holds.append(hold)
    assert np.mean(floors) < np.mean(holds)  # the conditional mean beats holding s_1 ...
    assert np.mean(floors) > 0.1 * np.mean(holds)  # ... but the skills are random: far from a perfect rollout
