"""benchmarks/local_optima.py: the stored segmentation's score, and the printed tables and figure."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from tvirl.data import contract as C


def test_the_true_path_score_sums_the_stored_options_and_flags_rows_that_do_not_fit(benchmark_script):
    bench = benchmark_script("local_optima")
    mask = torch.tensor([[True] * 9, [True] * 7 + [False] * 2])
    boundary = torch.zeros(2, 9, dtype=torch.bool)
    boundary[0, [3, 6]] = True  # options [0, 3), [3, 6), [6, 9)
    boundary[1, 1] = True  # [0, 1) is shorter than min_length 2
    batch = TensorDict({C.MASK: mask, C.SKILL_BOUNDARY: boundary}, batch_size=[2, 9])
    score = torch.randn(2, 9, 3)  # lengths 2, 3, 4
    value, fits = bench.true_path_score(score, batch, 2, 4)
    torch.testing.assert_close(value[0], score[0, 0, 1] + score[0, 3, 1] + score[0, 6, 1])
    assert fits.tolist() == [True, False]


def test_the_benchmark_prints_every_mode_and_draws_the_summary(tmp_path: Path, monkeypatch, capsys,
                                                               benchmark_script):
    torch.set_num_threads(1)
    figure = tmp_path / "optima.png"
    argv = ["local_optima.py", "--updates", "2", "--plot", str(figure), "--",
            f"data.root={tmp_path}", "data.name=optima_test", "data.params.num_trajectories=16",
            "data.split.test_fraction=0.25", "model.hidden_size=8", "model.z_dim=2", "train.batch_size=4"]
    monkeypatch.setattr(sys, "argv", argv)
    benchmark_script("local_optima").main()
    lines = capsys.readouterr().out.splitlines()
    rows = [line for line in lines if line.startswith(("| exact", "| annealed", "| truth"))]
    assert [row.split("|")[1].strip() for row in rows] == ["exact", "annealed", "truth"] * 2
    for row in rows[:3]:
        log_z, truth, f1_2, f1_5 = (float(cell) for cell in row.strip("|").split("|")[2:6])
        assert math.isfinite(log_z) and math.isfinite(truth)
        assert 0.0 <= f1_2 <= f1_5 <= 1.0
    assert figure.stat().st_size > 10_000
