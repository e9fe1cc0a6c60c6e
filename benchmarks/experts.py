"""Scripted-expert success rates and demonstration-collection throughput.

Success: seeds 0..N-1 per task (``--episodes``, the target is measured on 50; ``--first-seed``
splits a long measurement into parts).
Throughput: env steps/s of ``collect_demos``'s episode loop with 1 and 2 workers on one task,
next to the raw robosuite step rate measured in the same run (same controller, one process).
Worker start-up (process spawn, imports, env construction) is reported separately.

    python benchmarks/experts.py --tasks Lift PickPlaceCan --episodes 50
    python benchmarks/experts.py --tasks none --throughput-task PickPlaceCan --throughput-episodes 8
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tvirl.envs import TASKS, RobosuiteEnv, WaypointExpert, iter_episodes, run_episode

TARGETS = {"lift": 0.95, "pick_place": 0.80, "nut": 0.60}


def success_rates(tasks: list[str], episodes: int, max_steps: int, first_seed: int = 0) -> None:
    print(f"{'task':<18} {'success':>9} {'target':>7} {'mean T':>7} {'steps/s':>8}  failed seeds")
    for task in tasks:
        env = RobosuiteEnv(task, max_steps=max_steps)
        expert = WaypointExpert(env)
        ok, lengths, failed = 0, [], []
        start = time.perf_counter()
        for seed in range(first_seed, first_seed + episodes):
            ep = run_episode(env, expert, seed)
            ok += ep.success
            lengths.append(ep.num_steps)
            if not ep.success:
                failed.append(seed)
        rate = sum(lengths) / (time.perf_counter() - start)
        target = TARGETS[TASKS[task].kind]
        print(f"{task:<18} {ok:>4}/{episodes:<4} {target:>6.0%} {np.mean(lengths):>7.1f} {rate:>8.1f}  {failed}",
              flush=True)
        env.close()


def raw_rate(task: str, steps: int) -> float:
    env = RobosuiteEnv(task, max_steps=None)
    env.reset()
    suite, target = env.suite_env, env.to_suite_action(np.zeros(8))
    start = time.perf_counter()
    for _ in range(steps):
        suite.step(target)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def collection_rate(task: str, episodes: int, workers: int, max_steps: int) -> tuple[float, float]:
    """(steady env steps/s after the first episode, seconds until the first episode)."""
    start = time.perf_counter()
    first, steps = None, 0
    for ep in iter_episodes(task, list(range(episodes)), workers, {"max_steps": max_steps}):
        if first is None:
            first = time.perf_counter()
        else:
            steps += ep.num_steps
    return steps / (time.perf_counter() - first), first - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), help="task names, or 'none'")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first..first+episodes-1")
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--throughput-task", default="PickPlaceCan", help="task name, or 'none'")
    parser.add_argument("--throughput-episodes", type=int, default=8)
    parser.add_argument("--raw-steps", type=int, default=500)
    args = parser.parse_args()
    torch.set_num_threads(1)
    tasks = [] if args.tasks == ["none"] else args.tasks
    if tasks:
        success_rates(tasks, args.episodes, args.max_steps, args.first_seed)
    if args.throughput_task != "none":
        task = args.throughput_task
        print(f"\nthroughput on {task} ({args.throughput_episodes} episodes per setting)")
        print(f"raw robosuite step, 1 process  : {raw_rate(task, args.raw_steps):7.1f} steps/s")
        for workers in (1, 2):
            rate, startup = collection_rate(task, args.throughput_episodes, workers, args.max_steps)
            print(f"collection, {workers} worker(s)         : {rate:7.1f} env steps/s "
                  f"(after the first episode; {startup:.1f} s until it)", flush=True)


if __name__ == "__main__":
    main()
