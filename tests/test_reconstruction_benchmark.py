"""benchmarks/reconstruction.py: every method scored on the same held-out trajectories and dims."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from tvirl.modules import TVIModelConfig

TINY = [
    "data.name=synthetic_bench_test", "data.params.num_trajectories=20", "data.params.skills_per_trajectory=[2,3]",
    "data.split.test_fraction=0.25", "model.hidden_size=8", "model.num_layers=1", "model.z_dim=2",
    "train.batch_size=8", "train.batches_per_epoch=1", "train.pretrain_epochs=1", "train.joint_epochs=1",
    "train.checkpoint_every=1000", "logger.backend=null",
]


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory, benchmark_script) -> tuple[dict, Path, object]:
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("recon")
    bench = benchmark_script("reconstruction")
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
    # the default option model's code per option: primitives: one-hot type (K), parameters (action
    # dims), length fraction; amortised: z (model.z_dim=2)
    primitives = TVIModelConfig.segment_model == "primitives"
    width = TVIModelConfig.num_primitives + 8 + 1 if primitives else 2
    assert tvi["code_size"]["mean"] == pytest.approx((width + 1) * tvi["segments_per_trajectory"]["mean"] - 1)


def test_outputs_written(results) -> None:
    res, out, bench = results
    assert json.loads((out / "results.json").read_text())["summary"] == res["summary"]
    table = (out / "results.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| method")]
    assert [r.split(" | ")[0][2:] for r in rows] == list(bench.METHODS)
    assert "| — |" in rows[1]  # flat VAE: no boundaries
    for name in ("tvi", "flat_vae", "flat_dmp_ls", "hdmp_combined"):
        assert (out / f"recon_{name}.png").stat().st_size > 1000


def test_reference_rows_scored_like_the_methods(results) -> None:
    """hold_start and mean_motion encode nothing: their MSE follows from the data alone."""
    res, out, bench = results
    cfg = bench.compose_config([*TINY, f"data.root={out.parent / 'datasets'}", "device=cpu"])
    dataset = bench.make_dataset(cfg)
    _, train, _ = bench.split_states(dataset, "train")
    ids, test, _ = bench.split_states(dataset, "test")
    assert ids == res["test_ids"]
    s = res["summary"]
    for name in ("hold_start", "mean_motion"):
        assert s[name]["code_size"]["mean"] == 0
        assert s[name]["mse"]["std"] < 1e-12 and "boundary_f1" not in s[name]
    hold = [float(np.mean((t - t[:1]) ** 2)) for t in test]
    assert res["per_seed"]["hold_start"][0]["mse_per_trajectory"] == pytest.approx(hold)
    motion = bench.MeanMotion().fit(train)
    expected = [float(np.mean((motion.reconstruct(t).states - t) ** 2)) for t in test]
    assert res["per_seed"]["mean_motion"][1]["mse_per_trajectory"] == pytest.approx(expected)
    assert expected != pytest.approx(hold)


def test_reference_rows_values(benchmark_script) -> None:
    bench = benchmark_script("reconstruction")
    rng = np.random.default_rng(0)
    train = [np.cumsum(rng.normal(size=(n, 3)), 0) for n in (5, 7)]
    test = [rng.normal(size=(9, 3)), rng.normal(size=(4, 3))]
    hold = bench.HoldStart().fit(train)
    for t in test:
        rec = hold.reconstruct(t)
        np.testing.assert_array_equal(rec.states, np.repeat(t[:1], len(t), 0))
        assert rec.boundaries is None and hold.code_size(t) == 0
    motion = bench.MeanMotion().fit(train)
    # displacement from the start, the shorter trajectory's last one carried to step 7
    d0, d1 = train[0] - train[0][:1], train[1] - train[1][:1]
    d0 = np.concatenate([d0, np.repeat(d0[-1:], 2, 0)])
    expected = (d0 + d1) / 2
    got = motion.reconstruct(test[0]).states
    np.testing.assert_allclose(got[:7], test[0][:1] + expected)
    np.testing.assert_allclose(got[7:], np.repeat(test[0][:1] + expected[-1:], 2, 0))  # past the longest
    np.testing.assert_allclose(motion.reconstruct(test[1]).states, test[1][:1] + expected[:4])
    with pytest.raises(ValueError, match="state dims"):
        motion.reconstruct(np.zeros((5, 2)))


def test_overrides_after_list_flags(benchmark_script) -> None:
    """`key=value` words are Hydra overrides even right after --methods / --seeds."""
    bench = benchmark_script("reconstruction")
    args, overrides = bench.parse_args(
        ["--out", "o", "--seeds", "0", "1", "--methods", "hold_start", "mean_motion", "data=mocap",
         "data.params.clip_frames=25", "--threads", "1", "model.option_length=[4,8]"]
    )
    assert args.seeds == [0, 1] and args.methods == ["hold_start", "mean_motion"] and args.threads == 1
    assert overrides == ["data=mocap", "data.params.clip_frames=25", "model.option_length=[4,8]"]
    args, overrides = bench.parse_args(["--out=o", "--budget", "2"])
    assert str(args.out) == "o" and args.budget == 2.0 and overrides == []
    with pytest.raises(SystemExit):
        bench.parse_args(["--out", "o", "--methods", "not_a_method"])
