"""benchmarks/phase_endpoints.py: the cross-validated ridge error that says whether a phase's end is
a function of the start (joint space) or not."""

from __future__ import annotations

import numpy as np


def test_ridge_cv_recovers_a_linear_map_and_not_an_unrelated_target(benchmark_script):
    bench = benchmark_script("phase_endpoints")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 5))
    linear = x @ rng.normal(size=(5, 2)) + 0.01 * rng.normal(size=(100, 2))
    unrelated = rng.normal(size=(100, 2))
    assert (bench.ridge_cv(x, linear, 10, 1e-3) / linear.std(0) < 0.05).all()
    assert (bench.ridge_cv(x, unrelated, 10, 1.0) / unrelated.std(0) > 0.9).all()
