"""Time and score the DMP baselines on the synthetic skills benchmark (held-out split).

    OMP_NUM_THREADS=1 python benchmarks/dmp_speed.py [--n 600] [--test-fraction 0.33]

Builds the synthetic benchmark in memory (tvirl.data.synthetic), splits it by trajectory,
normalises the states with training-split statistics, fits each method on the training
split and reconstructs the held-out split. Prints per method: the wall time of fit() and
of reconstruct_many() (which encodes each held-out trajectory and rolls it out), the mean
reconstruction MSE (normalised units, all dims), and for the segmenting methods the
micro-averaged boundary precision/recall/F1 (tolerance 2) and the NMI/ARI of KMeans
clusters of the segment codes (k = number of skill types) against the true skill ids.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tvirl.baselines import DMP, FlatDMP, HierarchicalDMP, reconstruct_all, score_methods
from tvirl.data.sources import read_source
from tvirl.data.split import split_trajectories
from tvirl.data.transforms import apply_preprocessing
from tvirl.eval.segmentation import (
    boundaries_from_labels,
    boundary_scores_many,
    cluster_scores,
    cluster_segments,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=600, help="trajectories in the benchmark")
    parser.add_argument("--test-fraction", type=float, default=1 / 3)
    parser.add_argument("--noise", type=float, default=0.0, help="observation noise (std)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    source = read_source("synthetic", num_trajectories=args.n, observation_noise=args.noise)
    train_idx, test_idx = split_trajectories(args.n, args.test_fraction, args.seed)
    trajs, _ = apply_preprocessing([{"name": "normalize"}], source.trajectories, train_idx)
    train = [trajs[i].observation.astype(np.float64) for i in train_idx]
    test = [trajs[i].observation.astype(np.float64) for i in test_idx]
    true_ids = [trajs[i].skill_id for i in test_idx]
    true_bounds = [boundaries_from_labels(ids) for ids in true_ids]
    n_skills = len(source.info["skills"])

    methods = {
        "flat_dmp[ls]": FlatDMP(DMP(regression="ls")),
        "flat_dmp[lwr]": FlatDMP(DMP(regression="lwr")),
        "flat_dmp[rollout]": FlatDMP(DMP(regression="rollout")),
    }
    for criterion in ("acceleration", "speed_minima", "combined"):
        methods[f"hdmp[{criterion}]"] = HierarchicalDMP(criterion=criterion)
    methods["hdmp[combined,rollout]"] = HierarchicalDMP(
        DMP(regression="rollout"), criterion="combined"
    )

    lengths = [len(t) for t in test]
    print(
        f"synthetic: {len(train)} train / {len(test)} held-out trajectories, "
        f"{train[0].shape[1]} dims, held-out length {np.mean(lengths):.0f} "
        f"[{min(lengths)}, {max(lengths)}] steps, "
        f"{np.mean([len(b) + 1 for b in true_bounds]):.1f} skills each, noise {args.noise}"
    )
    print(
        f"{'method':24s} {'fit s':>6s} {'recon s':>8s} {'MSE':>9s} "
        f"{'P':>5s} {'R':>5s} {'F1':>5s} {'NMI':>5s} {'ARI':>5s}"
    )
    for name, method in methods.items():
        t0 = time.perf_counter()
        method.fit(train)
        t1 = time.perf_counter()
        recs = reconstruct_all({name: method}, test)[name]
        t2 = time.perf_counter()
        mse = score_methods({name: method}, test, {name: recs})[name].mean()
        line = f"{name:24s} {t1 - t0:6.3f} {t2 - t1:8.3f} {mse:9.2e}"
        if recs[0].boundaries is not None:
            bounds = [r.boundaries for r in recs]
            b = boundary_scores_many(bounds, true_bounds, tolerance=2, lengths=lengths)
            labels = cluster_segments(
                bounds, [r.segment_codes for r in recs], lengths, n_skills, args.seed
            )
            c = cluster_scores(labels, true_ids)
            line += f" {b.precision:5.2f} {b.recall:5.2f} {b.f1:5.2f} {c.nmi:5.2f} {c.ari:5.2f}"
        print(line)


if __name__ == "__main__":
    main()
