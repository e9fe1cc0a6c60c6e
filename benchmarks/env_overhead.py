"""Step-time overhead of RobosuiteEnv (TorchRL) over the raw robosuite step it wraps.

Both step the same robosuite env (same controller, same joint-velocity command sequence);
"raw" calls robosuite's ``env.step`` on precomputed absolute joint targets, "wrapper" calls
``RobosuiteEnv.step`` (action validation, reference integration, TensorDict in/out, specs).
Blocks alternate raw/wrapper so load changes on a shared machine hit both alike.

    python benchmarks/env_overhead.py [--task PickPlaceCan] [--steps 300] [--blocks 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from tvirl.envs import RobosuiteEnv


def _commands(steps: int) -> np.ndarray:
    t = np.arange(steps)[:, None] * 0.05
    arm = 0.3 * np.sin(2 * np.pi * 0.25 * t + np.arange(7))
    return np.concatenate([arm, np.sign(np.sin(t))], axis=1).astype(np.float32)


def _raw_block(env: RobosuiteEnv, commands: np.ndarray) -> float:
    env.reset()
    targets = [env.to_suite_action(a) for a in commands]  # same targets, computed outside the timer
    env.reset()
    suite = env.suite_env
    start = time.perf_counter()
    for target in targets:
        suite.step(target)
    return len(targets) / (time.perf_counter() - start)


def _wrapper_block(env: RobosuiteEnv, commands: np.ndarray) -> float:
    actions = torch.as_tensor(commands)
    td = env.reset()
    start = time.perf_counter()
    for action in actions:
        td = step_mdp(env.step(td.set("action", action)))
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="PickPlaceCan")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--blocks", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = RobosuiteEnv(args.task, max_steps=None)
    commands = _commands(args.steps)
    _wrapper_block(env, commands[:50])  # warm-up
    raw, wrapped = [], []
    for _ in range(args.blocks):
        raw.append(_raw_block(env, commands))
        wrapped.append(_wrapper_block(env, commands))
    r, w = statistics.median(raw), statistics.median(wrapped)
    print(f"task {args.task}, {args.blocks} blocks of {args.steps} steps, 1 thread")
    print(f"raw robosuite step : {r:7.1f} steps/s (median; blocks {[round(x) for x in raw]})")
    print(f"RobosuiteEnv.step  : {w:7.1f} steps/s (median; blocks {[round(x) for x in wrapped]})")
    print(f"wrapper overhead   : {100 * (r / w - 1):6.1f} % of the raw step time "
          f"({1000 * (1 / w - 1 / r):.2f} ms per step)")
    env.close()


if __name__ == "__main__":
    main()
