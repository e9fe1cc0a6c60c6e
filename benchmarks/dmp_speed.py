"""Time and score the DMP baselines on piecewise minimum-jerk trajectories.

    OMP_NUM_THREADS=1 python benchmarks/dmp_speed.py [--n 200] [--steps 100] [--dim 8]

Prints, per method, the wall time of fit() on the set and of reconstruct_many() (which
encodes each trajectory and rolls it out), the mean reconstruction MSE and, for H-DMP,
the micro-averaged boundary F1 (tolerance 2) against the true segment starts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tvirl.baselines.base import reconstruct_all, score_methods
from tvirl.baselines.dmp import DMP, FlatDMP
from tvirl.baselines.hdmp import HierarchicalDMP
from tvirl.eval.segmentation import aggregate_boundary_scores, boundary_scores


def piecewise_min_jerk(rng: np.random.Generator, n_steps: int, dim: int):
    """Rest-to-rest minimum-jerk reaches between random via points, 10-30 steps each."""
    cuts = [0]
    while n_steps - 1 - cuts[-1] > 30:
        cuts.append(cuts[-1] + int(rng.integers(10, 31)))
    cuts.append(n_steps - 1)
    points = rng.normal(size=(len(cuts), dim))
    states = np.empty((n_steps, dim))
    for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        t = np.linspace(0.0, 1.0, b - a + 1)[:, None]
        states[a : b + 1] = points[k] + (points[k + 1] - points[k]) * (
            10 * t**3 - 15 * t**4 + 6 * t**5
        )
    return states, np.array(cuts[1:-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--dim", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    data = [piecewise_min_jerk(rng, args.steps, args.dim) for _ in range(args.n)]
    trajs, truth = [s for s, _ in data], [b for _, b in data]
    methods = {
        "flat_dmp[ls]": FlatDMP(DMP(regression="ls")),
        "flat_dmp[lwr]": FlatDMP(DMP(regression="lwr")),
        "flat_dmp[rollout]": FlatDMP(DMP(regression="rollout")),
        "hdmp[acceleration,ls]": HierarchicalDMP(criterion="acceleration"),
        "hdmp[speed_minima,ls]": HierarchicalDMP(criterion="speed_minima"),
        "hdmp[speed_minima,rollout]": HierarchicalDMP(
            DMP(regression="rollout"), criterion="speed_minima"
        ),
    }
    print(
        f"{args.n} trajectories x {args.steps} steps x {args.dim} dims, "
        f"{np.mean([len(b) + 1 for b in truth]):.1f} true segments each"
    )
    print(f"{'method':28s} {'fit s':>8s} {'reconstruct s':>14s} {'MSE':>10s} {'boundary F1':>12s}")
    for name, method in methods.items():
        t0 = time.perf_counter()
        method.fit(trajs)
        t1 = time.perf_counter()
        recs = reconstruct_all({name: method}, trajs)
        t2 = time.perf_counter()
        mse = score_methods({name: method}, trajs, recs)[name].mean()
        f1 = "-"
        if recs[name][0].boundaries is not None:
            scores = [boundary_scores(r.boundaries, b) for r, b in zip(recs[name], truth)]
            f1 = f"{aggregate_boundary_scores(scores).f1:.3f}"
        print(f"{name:28s} {t1 - t0:8.3f} {t2 - t1:14.3f} {mse:10.2e} {f1:>12s}")


if __name__ == "__main__":
    main()
