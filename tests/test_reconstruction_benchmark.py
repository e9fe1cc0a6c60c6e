"""benchmarks/reconstruction.py: every method scored on the same held-out trajectories and dims."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def load_benchmark():
    spec = importlib.util.spec_from_file_location("recon_benchmark", ROOT / "benchmarks" / "reconstruction.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TINY = [
    "data.name=synthetic_bench_test", "data.params.num_trajectories=20", "data.params.skills_per_trajectory=[2,3]",
    "data.split.test_fraction=0.25", "model.hidden_size=8", "model.num_layers=1", "model.z_dim=2",
    "train.batch_size=8", "train.batches_per_epoch=1", "train.pretrain_epochs=1", "train.joint_epochs=1",
    "train.checkpoint_every=1000", "logger.backend=null",
]


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path, object]:
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("recon")
    bench = load_benchmark()
    cfg = bench.compose_config([*TINY, f"data.root={out / 'datasets'}", "device=cpu"])
    return bench.run_benchmark(cfg, [0, 1], budget=0.02, out_dir=out / "bench", score_train=3), out / "bench", bench


def test_same_trajectories_for_every_method(results) -> None:
    res, _, bench = results
    assert set(res["summary"]) == set(bench.METHODS)
    assert len(res["test_ids"]) == 5 and not set(res["test_ids"]) & set(res["train_ids"])
    for name in bench.METHODS:
        runs = res["per_seed"][name]
        assert [r["seed"] for r in runs] == [0, 1]
        for run in runs:
            assert run["test_ids"] == res["test_ids"]
            assert len(run["mse_per_trajectory"]) == 5
            assert all(math.isfinite(v) for v in run["mse_per_trajectory"])
            assert run["mse"] == pytest.approx(np.mean(run["mse_per_trajectory"]))


def test_summary_values(results) -> None:
    res, _, _ = results
    s = res["summary"]
    for name, stats in s.items():
        assert math.isfinite(stats["mse"]["mean"]) and stats["mse"]["n"] == 2
        assert math.isfinite(stats["train_mse"]["mean"]) and stats["train_mse"]["n"] == 2
    # segmenting methods have boundary and cluster scores; flat ones do not
    for name in ("tvi", "hdmp[acceleration]", "hdmp[combined]"):
        for key in ("boundary_f1", "boundary_precision", "boundary_recall", "nmi", "ari"):
            assert 0.0 <= s[name][key]["mean"] <= 1.0 or key == "ari"
    for name in ("flat_vae", "flat_dmp[ls]", "flat_dmp[rollout]"):
        assert "boundary_f1" not in s[name] and "nmi" not in s[name]
    # deterministic fits: the same MSE for every seed; a DMP fits these smooth curves closely
    assert s["flat_dmp[rollout]"]["mse"]["std"] == 0.0
    assert s["flat_dmp[rollout]"]["mse"]["mean"] < 0.05
    assert s["hdmp[combined]"]["mse"]["mean"] < s["flat_dmp[ls]"]["mse"]["mean"]
    # numbers encoded per trajectory: 8 dims x (15 weights + goal + start velocity); one z of 2
    assert s["flat_dmp[ls]"]["code_size"]["mean"] == 8 * 17
    assert s["flat_vae"]["code_size"]["mean"] == 2
    tvi = s["tvi"]
    assert tvi["code_size"]["mean"] == pytest.approx(3 * tvi["segments_per_trajectory"]["mean"] - 1)


def test_outputs_written(results) -> None:
    res, out, bench = results
    assert json.loads((out / "results.json").read_text())["summary"] == res["summary"]
    table = (out / "results.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| method")]
    assert [r.split(" | ")[0][2:] for r in rows] == list(bench.METHODS)
    assert "| — |" in rows[1]  # flat VAE: no boundaries
    for name in ("tvi", "flat_vae", "flat_dmp_ls", "hdmp_combined"):
        assert (out / f"recon_{name}.png").stat().st_size > 1000
