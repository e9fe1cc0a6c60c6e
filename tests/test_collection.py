"""Collection backends of hier_ddpg: 2 local worker processes, a local Ray cluster (smoke run
and a killed worker), and the one-line error of a missing Ray install."""

from __future__ import annotations

import functools
import sys

import pytest
import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModule
from torch import nn

from tvirl.envs import RobosuiteEnv
from tvirl.rl import CollectorWorkerError, batches, make_collector, require_ray

from conftest import ROOT

sys.path.insert(0, str(ROOT / "recipes"))

from hier_ddpg_utils import check_config  # noqa: E402

STEPS = 10  # episode length of the smoke envs


# a partial of a library class: Ray workers unpickle it without this test module
env_fn = functools.partial(RobosuiteEnv, "Lift", max_steps=STEPS, seed=0)


def policy() -> TensorDictModule:
    """A small real policy (its weights are what the collectors ship to their workers)."""
    torch.manual_seed(0)
    obs_dim = RobosuiteEnv("Lift", max_steps=STEPS).observation_spec["observation"].shape[-1]
    return TensorDictModule(nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh()), ["observation"], ["action"])


def check_batches(collector, workers: int, expected_batches: int) -> None:
    seen = []
    for data in batches(collector, workers):
        assert data.shape == (workers, 2 * STEPS)
        traj = data.get(("collector", "traj_ids"))
        assert len({int(t) for t in traj[:, 0]}) == workers  # one env per row, each its own trajectory
        assert torch.isfinite(data.get(("next", "observation"))).all()
        assert data.get(("next", "truncated"))[:, STEPS - 1].all()  # episodes of STEPS steps, per row
        seen.append(data)
    assert len(seen) == expected_batches


def test_two_local_workers_collect_one_row_each() -> None:
    collector = make_collector(env_fn, policy(), frames_per_batch=4 * STEPS, total_frames=8 * STEPS, num_workers=2)
    try:
        collector.set_seed(0)
        check_batches(collector, 2, 2)
    finally:
        collector.shutdown()


def test_a_local_ray_cluster_collects_and_a_killed_worker_stops_it_with_a_message() -> None:
    ray = pytest.importorskip("ray", reason='the ray extra is not installed (pip install -e ".[ray]")')
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})  # workers import this checkout
    try:
        collector = make_collector(env_fn, policy(), frames_per_batch=4 * STEPS, total_frames=8 * STEPS,
                                   num_workers=2, backend="ray")
        check_batches(collector, 2, 2)
        collector.shutdown()
        collector = make_collector(env_fn, policy(), frames_per_batch=4 * STEPS, total_frames=100 * STEPS,
                                   num_workers=2, backend="ray")
        stream = batches(collector, 2)
        next(stream)
        ray.kill(collector.remote_collectors[1])  # the worker's process is gone
        with pytest.raises(CollectorWorkerError, match="a collector worker died"):
            next(stream)
        collector.shutdown()
    finally:
        ray.shutdown()


def test_backend_ray_without_ray_is_one_line_naming_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails, as without the extra
    with pytest.raises(ImportError, match=r'pip install "tvirl\[ray\]"') as err:
        require_ray()
    assert "\n" not in str(err.value)
    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "hier_ddpg" / "hier_ddpg.yaml")
    cfg.method, cfg.collector.backend = "flat_rl", "ray"
    with pytest.raises(ImportError, match="collector.backend=ray needs Ray"):
        check_config(cfg)
    with pytest.raises(ValueError, match="unknown collector.backend"):
        make_collector(env_fn, None, frames_per_batch=4, total_frames=8, backend="slurm")
