"""Where the scripted expert's phases end: predictable in joint space, or only relative to the object?

    python benchmarks/phase_endpoints.py --demos /tmp/exp/lift100.hdf5 [--folds 10] [--ridge 1.0] [--offset 57 58 59]

For a file of tvirl's recorder (``recipes/collect_demos.py``: per-step ``skill_id``, joint state,
robot and object state), it takes each demo's state at the end of each expert phase and asks:

- **joint space**: how well does a ridge map from the start state and the task context at t = 0
  (standardised; cross-validated over ``--folds`` folds of demos) predict the arm's joint state
  there? Printed as the held-out RMS error per joint over the joint's spread across demos
  (1.0: no better than the mean).
- **the object's frame**: how much do the context entries that hold the gripper relative to the
  object (``--offset``: their indices in the context; by default its last three, Lift's
  ``gripper_to_cube_pos``; PickPlaceCan's ``Can_to_robot0_eef_pos`` comes first in its object
  state, ``--offset 50 51 52``) vary there across demos (cm, std per axis)?

A cloned joint-space option can be precise only if the first is small; the second says how
precise the demonstrations are where it matters (docs/hier_ddpg.md, option goals).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tvirl.data.readers.robomimic import read_robosuite_recording  # noqa: E402
from tvirl.envs.robosuite_env import ARM_DOF  # noqa: E402


def ridge_cv(features: np.ndarray, targets: np.ndarray, folds: int, ridge: float) -> np.ndarray:
    """Held-out RMS error per target column of a standardised ridge map, over ``folds`` folds."""
    errors = []
    for fold in range(folds):
        test = np.arange(fold, len(features), folds)
        train = np.setdiff1d(np.arange(len(features)), test)
        mean, std = features[train].mean(0), features[train].std(0) + 1e-8
        x = np.c_[(features[train] - mean) / std, np.ones(len(train))]
        weights = np.linalg.solve(x.T @ x + ridge * np.eye(x.shape[1]), x.T @ targets[train])
        errors.append(np.c_[(features[test] - mean) / std, np.ones(len(test))] @ weights - targets[test])
    return np.sqrt((np.concatenate(errors) ** 2).mean(0))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=Path, required=True, help="a recorder file (recipes/collect_demos.py)")
    parser.add_argument("--folds", type=int, default=10)
    parser.add_argument("--ridge", type=float, default=1.0)
    parser.add_argument("--offset", type=int, nargs="+", default=None,
                        help="context indices of the gripper-to-object offset (default: the last three)")
    args = parser.parse_args(argv)
    source = read_robosuite_recording(str(args.demos))
    demos = source.trajectories
    if any(d.skill_id is None or d.context is None for d in demos):
        raise SystemExit(f"{args.demos}: every demo needs per-step skill ids and a task context")
    width = demos[0].context.shape[1]
    offset = args.offset or list(range(width - 3, width))
    if not all(0 <= i < width for i in offset):
        raise SystemExit(f"--offset {offset}: the context has {width} entries")
    features = np.stack([np.r_[d.observation[0], d.context[0]] for d in demos])
    phases = sorted(set(np.concatenate([d.skill_id for d in demos]).tolist()))
    names = source.info.get("skill_names") or []
    print(f"{args.demos}: {len(demos)} demos, phases {phases}; ridge {args.ridge}, {args.folds}-fold")
    for phase in phases[:-1]:
        ends, offsets = [], []
        for d in demos:
            steps = np.flatnonzero(d.skill_id == phase)
            if len(steps) and steps[-1] + 1 < len(d.observation):
                ends.append(d.observation[steps[-1] + 1, :ARM_DOF])
                offsets.append(d.context[steps[-1] + 1, offset])
        if len(ends) < len(demos):
            print(f"phase {phase}: ends in {len(ends)} of {len(demos)} demos; skipped")
            continue
        ends, offsets = np.stack(ends), np.stack(offsets)
        relative = ridge_cv(features, ends, args.folds, args.ridge) / (ends.std(0) + 1e-9)
        label = names[phase] if phase < len(names) else phase
        print(f"end of phase {label}: joint state held-out error / spread {np.round(relative, 2).tolist()} "
              f"(median {np.median(relative):.2f}); gripper-to-object std {np.round(100 * offsets.std(0).astype(float), 2).tolist()} cm")


if __name__ == "__main__":
    main()
