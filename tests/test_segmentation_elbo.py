"""benchmarks/segmentation_elbo.py: the fixed segmentations, one shared model scored under each,
the learned prior, and the printed table (mean ± std over seeds, the truth's margin)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from tvirl.modules import OptionLengths, TVIModelConfig


def test_the_segmentations_regular_late_and_their_scoring_losses_share_the_model(benchmark_script):
    bench = benchmark_script("segmentation_elbo")
    mask = torch.ones(2, 7, dtype=torch.bool)
    assert bench.regular_starts(mask, 3).tolist() == [[True, False, False, True, False, False, True]] * 2
    boundary = torch.tensor([[True, False, False, True, False, False, True]])
    assert bench.shifted_starts(boundary, 2).tolist() == [[True, False, False, False, False, True, False]]  # 6 + 2 drops
    batch = TensorDict({("skill", "boundary"): boundary.expand(2, 7).clone(), ("collector", "mask"): mask}, [2, 7])
    bench.add_segmentations(batch, 3, 2)
    assert torch.equal(batch.get(("segmentation", "late")), bench.shifted_starts(boundary, 2).expand(2, 7))
    config = TVIModelConfig(3, 3, estimator="reinforce", hidden_size=4, num_layers=1, z_dim=2,
                            option_lengths=OptionLengths(2, 4))
    loss, _ = bench.make_loss(config, "learned", 1e-3)
    assert not loss.use_segmentation and isinstance(loss.prior, bench.OptionPrior)  # trained on random segments
    assert any(p is next(loss.prior.parameters()) for p in loss.parameters())  # the prior is trained too
    for name in bench.SEGMENTATIONS:
        scorer = bench.scoring_loss(loss, name)
        assert scorer.low_level is loss.low_level and scorer.variational is loss.variational and scorer.prior is loss.prior
        assert scorer.use_segmentation == (name != "random")
        if name != "random":
            assert scorer.tensor_keys.segmentation == ("segmentation", name)
    normal, _ = bench.make_loss(config, "normal", 1e-3)
    assert normal.prior is None


def test_summary_rows_give_mean_std_and_the_truth_s_margin_per_seed(benchmark_script):
    bench = benchmark_script("segmentation_elbo")
    per_seed = [{"true": 2.0, "late": 1.0, "regular": 1.5, "minutes": 1.0},
                {"true": 1.0, "late": 2.0, "regular": 0.0, "minutes": 3.0}]
    (row,) = bench.summary_rows([("paper", "learned", 0.01, per_seed)], ["true", "late", "regular"])
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:4] == ["paper", "learned", "0.01", "2"]
    assert cells[4] == "1.50 ± 0.50" and cells[5] == "1.50 ± 0.50" and cells[6] == "0.75 ± 0.75"
    assert cells[7] == "-0.25 ± 0.75"  # margins +0.5 and −1.0
    assert cells[8] == "2.00"


def test_the_benchmark_prints_one_row_per_cell(tmp_path: Path, monkeypatch, capsys, benchmark_script):
    torch.set_num_threads(1)
    argv = ["segmentation_elbo.py", "--updates", "2", "--seeds", "0", "1", "--noise", "0", "0.01",
            "--variants", "paper", "--", f"data.root={tmp_path}", "data.name=seg_elbo_test",
            "data.params.num_trajectories=16", "data.split.test_fraction=0.25", "model.hidden_size=8",
            "model.num_layers=1", "model.z_dim=2"]
    monkeypatch.setattr(sys, "argv", argv)
    benchmark_script("segmentation_elbo").main()
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| paper")]
    assert [r.split("|")[2].strip() + "/" + r.split("|")[3].strip() for r in rows] == [
        "normal/0", "learned/0", "normal/0.01", "learned/0.01"]
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        means = [float(c.split(" ± ")[0]) for c in cells[4:8]]
        assert cells[3] == "2" and all(math.isfinite(m) for m in means)
        assert float(cells[8].split(" ± ")[0]) == pytest.approx(means[0] - max(means[1:]), abs=0.3)
    assert (tmp_path / "seg_elbo_test-noise0.01").is_dir()  # one stored dataset per noise level


def test_noise_on_a_non_synthetic_source_is_refused(monkeypatch, benchmark_script):
    monkeypatch.setattr(sys, "argv", ["segmentation_elbo.py", "--noise", "0.01", "--", "data=robosuite",
                                      "data.path=/nonexistent.hdf5"])
    with pytest.raises(SystemExit, match="synthetic generator"):
        benchmark_script("segmentation_elbo").main()
