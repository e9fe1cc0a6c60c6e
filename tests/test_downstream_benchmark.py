"""benchmarks/downstream.py: the Table-2-style summary of a tasks x methods x seeds grid."""

from __future__ import annotations






def run(start: float, end: float, success: float) -> dict:
    history = [{"frames": 0, "eval/reward": start, "eval/success_rate": 0.0},
               {"frames": 100, "eval/reward": end, "eval/success_rate": success}]
    return {"final": history[-1], "history": history}


def test_table_gives_mean_and_std_over_seeds_at_the_end_and_before_training(benchmark_script):
    bench = benchmark_script("downstream")
    results = {("Lift", "tvi"): [run(4.0, 1.0, 0.0), run(2.0, 3.0, 1.0)], ("Lift", "flat_rl"): [run(0.5, 0.5, 0.0)]}
    final = bench.table(results, ["Lift", "PickPlaceCan"], ["tvi", "flat_rl"], 100)
    rows = {line.split("|")[1].strip(): line for line in final.splitlines() if line.startswith("| ")}
    assert "after 100 env steps" in final
    assert "2.00 ± 1.00 (n=2) \\| 0.50 ± 0.50 (n=2)" in rows["TVI (ours)"]
    assert "0.50 ± 0.00 (n=1)" in rows["Flat RL"] and rows["Flat RL"].endswith("| — \\| — |")
    start = bench.table(results, ["Lift"], ["tvi"], 100, index=0)
    assert "before training" in start and "3.00 ± 1.00 (n=2) \\| 0.00 ± 0.00 (n=2)" in start


def test_table_only_reads_finished_cells_and_runs_nothing(benchmark_script, tmp_path, monkeypatch, capsys):
    import json
    import sys

    bench = benchmark_script("downstream")
    cell = tmp_path / "Lift" / "tvi" / "seed0"
    cell.mkdir(parents=True)
    (cell / "metrics.json").write_text(json.dumps(run(1.0, 2.0, 1.0)))
    monkeypatch.setattr(bench.subprocess, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    monkeypatch.setattr(sys, "argv", ["downstream.py", "--tasks", "Lift", "--methods", "tvi", "flat_rl", "--seeds",
                                      "0", "1", "--frames", "100", "--out", str(tmp_path), "--table-only"])
    bench.main()
    text = (tmp_path / "table.md").read_text()
    assert "2.00 ± 0.00 (n=1)" in text and "| Flat RL | — \\| — |" in text
    assert (tmp_path / "curves_Lift.png").stat().st_size > 0 and "table and curves" in capsys.readouterr().out
