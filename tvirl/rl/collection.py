"""Collectors for hierarchical DDPG: one process, torchrl's multi-process collectors, or Ray.

``backend="local"``: torchrl's ``Collector`` (one worker, in this process) or
``MultiSyncCollector`` (one process per env on this machine, shared-memory weights).
``backend="ray"``: torchrl's ``RayCollector`` with one remote ``Collector`` per worker, placed by
Ray anywhere on the cluster it joins (``address``; ``None`` starts or finds a local one). Every
batch is laid out ``[workers, steps]`` (one row per env) in both.

A worker that dies (its process killed, its Ray actor lost) surfaces from :func:`batches` as a
:class:`CollectorWorkerError` with one clear line, so the recipe can stop with its last
checkpoint intact.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.weight_update import SharedMemWeightSyncScheme

BACKENDS = ("local", "ray")
RAY_MISSING = 'collector.backend=ray needs Ray, which is not installed: pip install "tvirl[ray]" (or -e ".[ray]")'


class CollectorWorkerError(RuntimeError):
    """A collector worker (process or Ray actor) died; collection stopped."""


def require_ray():
    """The ``ray`` module, or an ImportError naming the extra to install."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(RAY_MISSING) from err
    return ray


def make_collector(
    env_fn: Callable,
    policy: torch.nn.Module | None,
    *,
    frames_per_batch: int,
    total_frames: int,
    num_workers: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    ray_num_cpus: int | None = None,
) -> BaseCollector:
    """A collector of ``frames_per_batch`` frames per batch (all workers together); ``policy``
    ``None`` acts at random.

    ``ray_address``: a running cluster (``"auto"``, ``"ray://host:10001"``); ``None`` starts a
    local one with ``ray_num_cpus`` CPUs (all when ``None``). Each Ray worker reserves one CPU.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown collector.backend {backend!r}; expected one of {list(BACKENDS)}")
    if num_workers < 1:
        raise ValueError(f"collector.num_workers must be >= 1, got {num_workers}")
    if frames_per_batch % num_workers:
        raise ValueError(f"collector.frames_per_batch {frames_per_batch} is not a multiple of "
                         f"collector.num_workers {num_workers}")
    common = {"frames_per_batch": frames_per_batch, "total_frames": total_frames}
    if backend == "ray":
        require_ray()
        from torchrl.collectors.distributed import RayCollector

        init = {"address": ray_address, "num_cpus": None if ray_address else ray_num_cpus,
                "ignore_reinit_error": True, "include_dashboard": False, "log_to_driver": False}
        collector = RayCollector([env_fn] * num_workers, policy, collector_class=Collector, sync=True,
                                 ray_init_config=init, remote_configs={"num_cpus": 1}, **common)
        if policy is not None:  # start the weight sync: later calls send the current weights
            collector.update_policy_weights_(policy)
        return collector
    if num_workers > 1:
        # workers keep their own copy of the weights and take new ones at update_policy_weights_()
        schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)} if policy is not None else None
        return MultiSyncCollector([env_fn] * num_workers, policy, weight_sync_schemes=schemes, **common)
    return Collector(env_fn, policy, **common)


def _worker_failures() -> tuple[type[BaseException], ...]:
    """The exceptions by which a dead worker shows: Ray's actor/worker errors when Ray is there,
    a closed pipe of a multi-process collector."""
    failures: tuple[type[BaseException], ...] = (EOFError, BrokenPipeError, ConnectionResetError)
    try:
        from ray.exceptions import RayActorError, WorkerCrashedError
    except ImportError:
        return failures
    return (*failures, RayActorError, WorkerCrashedError)


def batches(collector: BaseCollector, num_workers: int) -> Iterator[TensorDictBase]:
    """The collector's batches as ``[workers, steps]``, trajectory ids unique across the rows
    (``id · workers + row``); a dead worker raises :class:`CollectorWorkerError`."""
    failures = _worker_failures()
    iterator = iter(collector)
    while True:
        try:
            data = next(iterator)
        except StopIteration:
            return
        except failures as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise CollectorWorkerError(f"a collector worker died ({type(err).__name__}: {first[:300]})") from err
        data = data.reshape(num_workers, -1)
        # a remote Collector numbers its trajectories from 0 on its own: make them unique per row
        traj = data.get(("collector", "traj_ids"))
        rows = torch.arange(num_workers, device=traj.device).view(-1, *([1] * (traj.ndim - 1)))
        data.set(("collector", "traj_ids"), traj * num_workers + rows)
        yield data
