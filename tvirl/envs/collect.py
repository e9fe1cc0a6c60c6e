"""Collect expert demonstrations with parallel workers (one env per process, one seed per episode).

Episode ``i`` of a run always uses seed ``seed + i``, and results are consumed in seed order,
so a collection is reproducible and independent of the number of workers: the file holds the
first ``num_demos`` successful seeds.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import torch
from tqdm import tqdm

from tvirl.envs.experts import WaypointExpert
from tvirl.envs.recorder import DemoRecorder, env_args
from tvirl.envs.robosuite_env import RobosuiteEnv
from tvirl.envs.rollout import Episode, run_episode
from tvirl.envs.tasks import check_robot, get_task

_WORKER: tuple[RobosuiteEnv, WaypointExpert, float] | None = None


def _init_worker(task: str, env_kwargs: dict, noise: float = 0.0) -> None:
    global _WORKER
    torch.set_num_threads(1)
    env = RobosuiteEnv(task, **env_kwargs)
    _WORKER = (env, WaypointExpert(env), noise)


def _run(seed: int) -> Episode:
    env, expert, noise = _WORKER
    return run_episode(env, expert, seed, noise=noise)


def iter_episodes(
    task: str, seeds: list[int], num_workers: int = 1, env_kwargs: dict | None = None,
    start_method: str = "spawn", noise: float = 0.0,
) -> Iterator[Episode]:
    """Yield one expert episode per seed, in seed order, run by ``num_workers`` processes
    (``noise``: std of the execution noise on the arm commands, see :func:`run_episode`)."""
    env_kwargs = dict(env_kwargs or {})
    if num_workers <= 1:
        _init_worker(task, env_kwargs, noise)
        for seed in seeds:
            yield _run(seed)
        return
    ctx = mp.get_context(start_method)
    pool = ctx.Pool(num_workers, initializer=_init_worker, initargs=(task, env_kwargs, noise))
    try:
        yield from pool.imap(_run, seeds, chunksize=1)
    finally:
        pool.terminate()
        pool.join()


@dataclass
class CollectionSummary:
    """What a collection did: counts, the seeds kept and the throughput in env steps/s.

    ``seconds`` and ``steps_per_second`` cover the whole run, worker start-up included
    (``benchmarks/experts.py`` measures the steady rate).
    """

    task: str
    out: str
    num_demos: int
    attempts: int
    success_rate: float
    env_steps: int
    seconds: float
    steps_per_second: float
    num_workers: int
    seeds: list[int] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def collect_demos(
    task: str,
    num_demos: int,
    out: str,
    *,
    robot: str = "Sawyer",
    seed: int = 0,
    num_workers: int = 1,
    max_attempts: int | None = None,
    overwrite: bool = False,
    env_kwargs: dict | None = None,
    progress: bool = True,
    noise: float = 0.0,
) -> CollectionSummary:
    """Run the scripted expert until ``num_demos`` successes; write them to ``out`` (hdf5).

    ``noise`` > 0 perturbs every executed arm command by N(0, noise²) and records the expert's
    clean commands as ``expert_actions`` (DART-style collection, :func:`~tvirl.envs.rollout.run_episode`).
    Failed episodes are counted and dropped. At most ``max_attempts`` episodes are run
    (default ``2 * num_demos + 10``); if they yield fewer successes, the file holds those and a
    warning says so. ``out`` is written atomically and refused if it exists unless ``overwrite``.
    """
    get_task(task)
    check_robot(robot)
    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0 (a std of the arm command), got {noise}")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    env_kwargs = {"robot": robot, **(env_kwargs or {})}
    attempts_cap = max_attempts or 2 * num_demos + 10
    seeds = [seed + i for i in range(attempts_cap)]
    args = env_args(task, env_kwargs)
    kept, attempts, steps = [], 0, 0
    start = time.perf_counter()
    with DemoRecorder(out, args, overwrite=overwrite, command_noise=noise) as rec:
        bar = tqdm(total=num_demos, desc=f"{task} demos", disable=not progress, unit="demo")
        for episode in iter_episodes(task, seeds, num_workers, env_kwargs, noise=noise):
            attempts += 1
            steps += episode.num_steps
            if episode.success:
                rec.add(episode)
                kept.append(episode.seed)
            bar.set_postfix(success=f"{len(kept) / attempts:.0%}", tries=attempts, refresh=False)
            bar.update(int(episode.success))
            if len(kept) >= num_demos:
                break
        bar.close()
    seconds = time.perf_counter() - start
    if len(kept) < num_demos:
        warnings.warn(
            f"{task}: only {len(kept)} of {num_demos} demos succeeded in {attempts} attempts; "
            f"{out} holds those (raise max_attempts for more)"
        )
    return CollectionSummary(
        task=task, out=str(out), num_demos=len(kept), attempts=attempts,
        success_rate=len(kept) / max(attempts, 1), env_steps=steps, seconds=seconds,
        steps_per_second=steps / seconds, num_workers=num_workers, seeds=kept,
    )
