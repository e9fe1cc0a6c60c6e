"""Build time of the synthetic benchmark and [B, T] batch throughput of the TrajectoryBatcher.

    python benchmarks/data_throughput.py [--trajectories 2000] [--batch-size 32] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import load_dataset


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trajectories", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--max-length", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    builds, rates = [], []
    with tempfile.TemporaryDirectory() as root:
        for k in range(args.repeats):
            config = {
                "source": "synthetic", "name": f"syn{k}", "root": root,
                "params": {"num_trajectories": args.trajectories, "seed": 0},
                "preprocessing": [{"name": "normalize"}, {"name": "state_difference_actions"}],
            }
            start = time.perf_counter()
            dataset = load_dataset(config)
            builds.append(time.perf_counter() - start)
            batcher = TrajectoryBatcher(dataset, "train", args.batch_size, args.max_length, seed=k)
            start, count = time.perf_counter(), 0
            for _ in range(3):
                for batch in batcher:
                    count += 1
            rates.append(count / (time.perf_counter() - start))
    print(f"threads={args.threads} repeats={args.repeats}")
    print(f"build {args.trajectories} synthetic trajectories: median {statistics.median(builds):.2f} s "
          f"(min {min(builds):.2f}, max {max(builds):.2f})")
    print(f"TrajectoryBatcher B={args.batch_size} T<={args.max_length}: median {statistics.median(rates):.0f} batches/s "
          f"(min {min(rates):.0f}, max {max(rates):.0f})")


if __name__ == "__main__":
    main()
