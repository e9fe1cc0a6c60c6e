"""Collector throughput of the hier_ddpg pipeline next to the raw robosuite step rate.

    python benchmarks/collector_throughput.py --task Lift --frames 2000

Prints env steps/s of (1) the raw RobosuiteEnv with random actions, (2) the transformed env
driven by the DDPG exploration policy in one process, (3) torchrl's ``Collector`` with one
env and (4) ``MultiSyncCollector`` with two worker processes — all in the same run. The first
collected batch (env construction, first-episode warm-up) is not timed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

from hier_ddpg_utils import env_factory, make_collector, make_exploration

from tvirl.envs import RobosuiteEnv
from tvirl.modules import TVIModelConfig
from tvirl.rl import DeterministicActor, FlatActor, JointSpaceMap


def config(args) -> OmegaConf:
    return OmegaConf.create({
        "env": {"task": args.task, "robot": "Sawyer", "max_steps": args.max_steps, "reward_shaping": True,
                "max_joint_velocity": 1.0, "control_freq": 20, "gripper_step": 0.1},
        "collector": {"frames_per_batch": args.frames_per_batch, "num_workers": 1},
        "exploration": {"theta": 0.15, "sigma": 0.2, "dt": 1.0, "eps_init": 1.0, "eps_end": 1.0,
                        "annealing_frames": 10**6},
    })


def raw_rate(task: str, steps: int) -> float:
    env = RobosuiteEnv(task, max_steps=None, seed=0)
    env.reset()
    env.rollout(20, break_when_any_done=False)  # warm-up
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def collector_rate(cfg, policy, env_fn, workers: int, frames: int) -> float:
    cfg.collector.num_workers = workers
    collector = make_collector(cfg, env_fn, policy, frames + cfg.collector.frames_per_batch)
    collector.set_seed(0)
    it = iter(collector)
    next(it)  # not timed: construction and warm-up
    start, done = time.perf_counter(), 0
    for data in it:
        done += data.numel()
    rate = done / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--frames", type=int, default=2000, help="timed frames per measurement")
    parser.add_argument("--frames-per-batch", type=int, default=200)
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--hidden", type=int, default=TVIModelConfig.hidden_size)
    parser.add_argument("--layers", type=int, default=TVIModelConfig.num_layers)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = config(args)
    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    probe = RobosuiteEnv(args.task)
    context_dim = probe.observation_spec["robot_state"].shape[-1] + probe.observation_spec["object_state"].shape[-1]
    probe.close()
    actor = DeterministicActor(FlatActor(8, 8, joint_map, hidden_size=args.hidden, num_layers=args.layers,
                                         context_dim=context_dim))
    env_fn = env_factory(cfg, joint_map, actor.make_tensordict_primer())
    spec = env_fn().action_spec
    policy = make_exploration(cfg, actor, spec, "cpu")
    print(f"task {args.task}, actor LSTM {args.layers}x{args.hidden}, {args.frames} timed frames, "
          f"frames_per_batch {args.frames_per_batch}, torch threads 1 per process")
    raw = raw_rate(args.task, args.frames)
    print(f"raw RobosuiteEnv (random actions):   {raw:8.1f} steps/s")
    env = env_fn()
    env.rollout(20, policy)
    start = time.perf_counter()
    with torch.no_grad():
        env.rollout(args.frames, policy, break_when_any_done=False)
    print(f"transformed env + policy, rollout:  {args.frames / (time.perf_counter() - start):8.1f} steps/s")
    env.close()
    for workers in (1, 2):
        rate = collector_rate(cfg, policy, env_fn, workers, args.frames)
        name = "Collector (1 env)" if workers == 1 else "MultiSyncCollector (2 workers)"
        print(f"{name + ':':36s}{rate:8.1f} steps/s")


if __name__ == "__main__":
    main()
