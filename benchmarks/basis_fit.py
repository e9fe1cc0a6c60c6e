"""How well can π's basis represent each true skill? The residual of the best per-option fit.

    python benchmarks/basis_fit.py [--degrees 3 6 10] [key=value ...]   (tvi_offline data overrides)

For every held-out trajectory and every true skill segment (``("skill", "id")``), the segment's
actions are fitted by least squares with the segment decoder's basis (Legendre polynomials of
the given degree in the option's phase over the longest option, ``model.option_length[1]``):
the error an unlimited code z could reach. Prints the residual RMS overall and per skill type,
next to the actions' RMS, so one sees which skills a basis cannot draw.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tvirl.data import contract as C  # noqa: E402
from tvirl.data.storage import load_dataset  # noqa: E402
from tvirl.modules import model_config_from_hydra  # noqa: E402
from tvirl.modules.segmental import legendre_increments  # noqa: E402


def residuals(dataset, degree: int, horizon: int) -> dict[str, tuple[float, int]]:
    """Per skill name: (sum of squared residuals, number of values) over the held-out split."""
    basis = legendre_increments(horizon, degree).double()
    starts, lengths = dataset.episode_bounds
    names = dataset.metadata["source_info"].get("skills")
    out: dict[str, list] = {}
    for i in dataset.split_ids("test"):
        s, n = int(starts[i]), int(lengths[i])
        actions = dataset.data[C.ACTION][s : s + n].double()
        ids = dataset.data[C.SKILL_ID][s : s + n].numpy()
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(ids)) + 1, [n]])
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            if hi - lo > horizon:
                continue
            fit = torch.linalg.lstsq(basis[: hi - lo], actions[lo:hi]).solution
            name = names[int(ids[lo])] if names else str(int(ids[lo]))
            entry = out.setdefault(name, [0.0, 0])
            entry[0] += float(((actions[lo:hi] - basis[: hi - lo] @ fit) ** 2).sum())
            entry[1] += actions[lo:hi].numel()
    return {k: (v[0], v[1]) for k, v in sorted(out.items())}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    overrides = [a for a in argv if "=" in a and not a.startswith("-")]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", type=int, nargs="+", default=[3, 6, 10])
    args = parser.parse_args([a for a in argv if a not in overrides])
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        cfg = compose("tvi_offline", overrides=["run_dir=unused", *overrides])
    dataset = load_dataset(OmegaConf.to_container(cfg.data, resolve=True))
    if not dataset.metadata["has_skills"]:
        raise SystemExit(f"dataset {dataset.dataset_id} has no ground-truth skills")
    horizon = model_config_from_hydra(cfg, dataset.metadata).option_lengths.max
    actions = dataset.data[C.ACTION]
    print(f"dataset {dataset.dataset_id}: horizon {horizon} steps; action RMS {float(actions.pow(2).mean().sqrt()):.4f}")
    for degree in args.degrees:
        per_skill = residuals(dataset, degree, horizon)
        total = np.sqrt(sum(v[0] for v in per_skill.values()) / sum(v[1] for v in per_skill.values()))
        detail = ", ".join(f"{k} {np.sqrt(v[0] / v[1]):.4f}" for k, v in per_skill.items())
        print(f"degree {degree:2d}: residual RMS {total:.4f}  ({detail})")


if __name__ == "__main__":
    main()
