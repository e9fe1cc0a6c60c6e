"""benchmarks/segmentation_elbo.py: fixed segmentations, the printed tables and the re-scoring."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from tvirl.modules import OptionLengths, TVIModelConfig





def test_regular_starts_and_rescoring_keeps_the_parameters(benchmark_script):
    bench = benchmark_script("segmentation_elbo")
    batch = TensorDict({}, batch_size=[2, 7])
    starts = bench.regular_starts(batch, 3)
    assert starts.tolist() == [[True, False, False, True, False, False, True]] * 2
    config = TVIModelConfig(3, 3, estimator="reinforce", hidden_size=4, num_layers=1, z_dim=2, option_lengths=OptionLengths(2, 4))
    loss, _ = bench.make_loss(config, "regular", 1e-3)
    assert loss.use_segmentation and loss.tensor_keys.segmentation == bench.REGULAR_KEY
    for other in ("true", "random"):
        rescored = bench.rescore(loss, other)
        assert rescored.low_level is loss.low_level and rescored.variational is loss.variational
        assert rescored.use_segmentation == (other == "true")


def test_the_benchmark_prints_both_tables(tmp_path: Path, monkeypatch, capsys, benchmark_script):
    torch.set_num_threads(1)
    argv = ["segmentation_elbo.py", "--updates", "2", "--variants", "paper", "phase_fixed",
            f"data.root={tmp_path}", "data.name=seg_elbo_test", "data.params.num_trajectories=16",
            "data.split.test_fraction=0.25", "model.hidden_size=8", "model.num_layers=1", "model.z_dim=2"]
    monkeypatch.setattr(sys, "argv", argv)
    benchmark_script("segmentation_elbo").main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("| paper", "| phase_fixed"))]
    first, cross = rows[:6], rows[6:]
    assert len(first) == 6 and len(cross) == 6  # 2 variants x 3 segmentations, twice
    for row in first:
        log_pi, kl, bound, mse = (float(cell) for cell in row.strip("|").split("|")[2:6])
        assert kl >= 0 and math.isclose(bound, log_pi - kl, abs_tol=0.02) and mse > 0
    for row, trained in zip(cross, ["true", "regular", "random"] * 2):
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[1] == trained and len(cells) == 5 and all(math.isfinite(float(c)) for c in cells[2:])
