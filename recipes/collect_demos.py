"""Collect scripted-expert demonstrations of a robosuite task into a robomimic-layout hdf5 file.

    python recipes/collect_demos.py task=Lift num_demos=5 out=demos/lift.hdf5
    python recipes/collect_demos.py task=PickPlaceCan num_demos=200 num_workers=2 out=can.hdf5
    python recipes/collect_demos.py task=Lift num_demos=200 noise=0.2 out=lift_dart.hdf5   # DART-style
    python recipes/tvi_offline.py data=robosuite data.path=demos/lift.hdf5 train=smoke

Each kept episode carries its per-step skill (phase) ids; see docs/envs.md.
"""

from __future__ import annotations

import json
import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from tvirl.envs.collect import collect_demos


@hydra.main(config_path="conf", config_name="collect_demos", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        summary = collect_demos(
            cfg.task,
            cfg.num_demos,
            cfg.out,
            robot=cfg.robot,
            seed=cfg.seed,
            num_workers=cfg.num_workers,
            max_attempts=cfg.max_attempts,
            overwrite=cfg.overwrite,
            env_kwargs=OmegaConf.to_container(cfg.env, resolve=True),
            progress=cfg.progress,
            noise=cfg.noise,
        )
    except (ValueError, FileExistsError, IsADirectoryError) as err:
        sys.exit(f"error: {err}")
    info = summary.as_dict()
    info["seeds"] = f"{len(info['seeds'])} seeds from {cfg.seed}"
    print(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
