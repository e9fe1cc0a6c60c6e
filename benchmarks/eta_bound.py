"""The least open-loop rollout error any high-level policy can reach on the synthetic benchmark.

    python benchmarks/eta_bound.py [--samples 64] [--max-tries 20000] [key=value ...]   (tvi_offline data overrides)

η's rollout score (``high_level_reconstruction_mse``, docs/evaluation.md) rolls η → π out from a
held-out trajectory's first state s_1 alone, without seeing the rest. The synthetic generator
(:mod:`tvirl.data.synthetic`) draws every skill, its parameters and its duration at random given
the state, so the future is not a function of s_1: the best deterministic rollout under squared
error is the conditional mean E[s_t | s_1], and its error is a floor for every η. This script
estimates that floor by Monte Carlo. For every held-out trajectory that fits one window
(``data.max_length``), it regenerates the trajectory from its seed and samples continuations of
its s_1 from the generator. It keeps those with the trajectory's own length, which gives the
predictor the length as well and so makes the floor a lower bound still. It scores the mean
continuation with the metric's own definition (per-trajectory MSE over s_2..s_T and all dims, in
the dataset's normalised units). Next to that it prints holding s_1, the metric's trivial
baseline.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tvirl.data.storage import load_dataset  # noqa: E402
from tvirl.data.synthetic import make_trajectory  # noqa: E402


def normaliser(dataset) -> tuple[np.ndarray, np.ndarray]:
    """The observation's (mean, std) that the stored dataset was standardised with."""
    for step in dataset.metadata["preprocessing"]:
        if step.get("name") == "normalize":
            stats = step["stats"]["observation"]
            return np.asarray(stats["mean"]), np.asarray(stats["std"])
    raise SystemExit(f"dataset {dataset.dataset_id} is not normalised; this script scores in normalised units")


def floor_of(trajectory: np.ndarray, params: dict, samples: int, max_tries: int, rng: np.random.Generator,
             scale: np.ndarray) -> tuple[float, float, int]:
    """(conditional-mean MSE, hold-s_1 MSE, continuations kept) for one trajectory ``[T, D]``."""
    length, kept = len(trajectory), []
    lo, hi = params["skills_per_trajectory"]
    for _ in range(max_tries):
        skills = int(rng.integers(lo, hi + 1))
        states, _ = make_trajectory(rng, trajectory.shape[1], skills, params["skill_duration"], start=trajectory[0])
        if len(states) == length:
            kept.append(states)
            if len(kept) == samples:
                break
    target = trajectory[1:] / scale
    mean = np.mean(kept, 0)[1:] / scale if kept else np.repeat(trajectory[:1], length - 1, 0) / scale
    hold = np.repeat(trajectory[:1], length - 1, 0) / scale
    # the mean of n draws misses E[s | s_1, T] by Var / n more: E|s − mean|² = floor · (1 + 1/n)
    shrink = len(kept) / (len(kept) + 1) if kept else 1.0
    return float(((mean - target) ** 2).mean()) * shrink, float(((hold - target) ** 2).mean()), len(kept)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=64, help="continuations kept per trajectory")
    parser.add_argument("--max-tries", type=int, default=20_000, help="continuations drawn at most per trajectory")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args([a for a in argv if a not in overrides])
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        cfg = compose("tvi_offline", overrides=["run_dir=unused", *overrides])
    if cfg.data.source != "synthetic":
        raise SystemExit(f"data.source={cfg.data.source}: the floor needs the synthetic generator")
    params = OmegaConf.to_container(cfg.data.params, resolve=True)
    if params.get("observation_noise", 0.0):
        raise SystemExit("observation_noise > 0: the floor is computed for noise-free trajectories")
    dataset = load_dataset(OmegaConf.to_container(cfg.data, resolve=True))
    _, scale = normaliser(dataset)
    rng = np.random.default_rng(args.seed)
    floors, holds, kept, skipped = [], [], [], 0
    for i in dataset.split_ids("test"):
        gen = np.random.default_rng([params["seed"], i])
        skills = int(gen.integers(params["skills_per_trajectory"][0], params["skills_per_trajectory"][1] + 1))
        trajectory, _ = make_trajectory(gen, params["state_dim"], skills, params["skill_duration"])
        if len(trajectory) - 1 > cfg.data.max_length:
            skipped += 1
            continue
        floor, hold, count = floor_of(trajectory.astype(np.float64), params, args.samples, args.max_tries, rng, scale)
        floors.append(floor), holds.append(hold), kept.append(count)
    print(f"held-out trajectories scored: {len(floors)} (skipped {skipped} longer than data.max_length="
          f"{cfg.data.max_length}); continuations kept per trajectory: median {int(np.median(kept))}, "
          f"min {min(kept)}")
    print(f"conditional-mean rollout MSE (the floor for any eta): {np.mean(floors):.3f} "
          f"(median {np.median(floors):.3f})")
    print(f"hold s_1 MSE on the same trajectories: {np.mean(holds):.3f}")


if __name__ == "__main__":
    main()
