"""benchmarks/downstream.py: the Table-2-style summary of a tasks x methods x seeds grid, its per-task
inputs, and a real (tiny) grid that is interrupted and resumed cell by cell."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def run(start: float, end: float, success: float) -> dict:
    history = [{"frames": 0, "eval/reward": start, "eval/success_rate": 0.0},
               {"frames": 100, "eval/reward": end, "eval/success_rate": success}]
    return {"final": history[-1], "history": history}


def rows(text: str) -> dict:
    return {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}


def test_table_gives_mean_and_std_over_seeds_at_the_end_and_before_training(benchmark_script):
    bench = benchmark_script("downstream")
    results = {("Lift", "tvi"): [run(4.0, 1.0, 0.0), run(2.0, 3.0, 1.0)], ("Lift", "flat_rl"): [run(0.5, 0.5, 0.0)]}
    final = bench.table(results, ["Lift", "PickPlaceCan"], ["tvi", "flat_rl"], 100)
    assert "after 100 env steps" in final and rows(final)["Task"].endswith("| TVI (ours) | Flat RL |")
    assert rows(final)["Lift"] == "| Lift | 2.00 ± 1.00 (n=2) \\| 0.50 ± 0.50 (n=2) | 0.50 ± 0.00 (n=1) \\| 0.00 ± 0.00 (n=1) |"
    assert rows(final)["PickPlaceCan"] == "| PickPlaceCan | — \\| — | — \\| — |"
    start = bench.table(results, ["Lift"], ["tvi"], 100, index=0)
    assert "before RL" in start and "3.00 ± 1.00 (n=2) \\| 0.00 ± 0.00 (n=2)" in start
    assert "before RL" in bench.table(results, ["Lift"], ["tvi"], 0)  # a before-RL grid: its only evaluation


def test_table_only_reads_finished_cells_and_runs_nothing(benchmark_script, tmp_path, monkeypatch, capsys):
    bench = benchmark_script("downstream")
    for seed, metrics in ((0, run(1.0, 2.0, 1.0)), (1, {**run(1.0, 8.0, 1.0), "final": {"frames": 50}})):
        cell = tmp_path / "Lift" / "tvi" / f"seed{seed}"
        cell.mkdir(parents=True)
        (cell / "metrics.json").write_text(json.dumps(metrics))  # seed 1 stopped at 50 of 100 frames
    monkeypatch.setattr(bench.subprocess, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    monkeypatch.setattr(sys, "argv", ["downstream.py", "--tasks", "Lift", "--methods", "tvi", "flat_rl", "--seeds",
                                      "0", "1", "--frames", "100", "--out", str(tmp_path), "--table-only"])
    bench.main()
    text = (tmp_path / "table.md").read_text()
    assert "| Lift | 2.00 ± 0.00 (n=1) \\| 1.00 ± 0.00 (n=1) | — \\| — |" in text
    assert (tmp_path / "curves_Lift.png").stat().st_size > 0 and "table and curves" in capsys.readouterr().out


def test_cell_commands_carry_each_tasks_demos_checkpoint_and_overrides(benchmark_script, tmp_path):
    bench = benchmark_script("downstream")
    demos, ckpt = tmp_path / "bread.hdf5", tmp_path / "tvi_bread"
    demos.touch(), ckpt.mkdir()
    args, extra = bench.parse(["--tasks", "Lift", "PickPlaceBread", "--methods", "flat_il", "--frames", "0",
                               "--demos", f"Lift={demos}", "--demos", f"PickPlaceBread={demos}", "--checkpoint",
                               f"PickPlaceBread={ckpt}", "--task-arg", "Lift:bc.updates=7",
                               "--demos", f"PickPlaceMilk={tmp_path / 'not_yet.hdf5'}", "--out", str(tmp_path),  # Milk: not run, ignored
                               "--", "eval.episodes=3"])
    bread = bench.cell_command("PickPlaceBread", "flat_il", 1, args, extra)
    assert {f"data.path={demos}", "data.name=downstream_PickPlaceBread_bread", f"checkpoint={ckpt}", "seed=1",
            "collector.total_frames=0", "env.max_steps=300", "eval.episodes=3"} <= set(bread)
    lift = bench.cell_command("Lift", "flat_il", 0, args, extra)
    assert {"env.max_steps=150", "bc.updates=7"} <= set(lift) and not any(a.startswith("checkpoint=") for a in lift)
    assert "env.max_steps=20" in bench.cell_command("Lift", "flat_il", 0, args, ["env.max_steps=20"])
    state = bench.cell_dir(tmp_path, "Lift", "flat_il", 0) / "state.pt"
    state.parent.mkdir(parents=True)
    state.touch()  # an interrupted run: resumed, not restarted
    assert bench.cell_command("Lift", "flat_il", 0, args, extra)[-1] == "resume=true"


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "Lift", "PickPlaceCan", "--methods", "flat_il", "--demos", "Lift=X"], "does not exist"),
    (["--tasks", "Lift", "PickPlaceCan", "--methods", "flat_il"], "missing for ['Lift', 'PickPlaceCan']"),
    (["--tasks", "Lift", "--methods", "tvi"], "needs --checkpoint for every task"),
    (["--tasks", "Lift", "--demos", "Lyft=X"], "TASK one of"),
    (["--tasks", "Lift", "--frames", "-1"], "expected >= 0"),
])
def test_bad_grid_input_is_refused_before_any_cell_runs(benchmark_script, argv, message, capsys):
    bench = benchmark_script("downstream")
    with pytest.raises(SystemExit):
        bench.parse(argv)
    assert message in capsys.readouterr().err


def test_interrupted_before_rl_grid_resumes_cell_by_cell(benchmark_script, tmp_path, monkeypatch, capsys):
    """Three real recipe cells (flat_rl seeds 0, 1 and flat_il seed 0 on Lift, tiny sizes, 0 env steps):
    interrupted while the second runs, the rerun runs only the second and third, and the table holds
    each cell's own evaluation."""
    from tvirl.envs import collect_demos

    bench = benchmark_script("downstream")
    demos = tmp_path / "lift.hdf5"
    collect_demos("Lift", 2, str(demos), seed=0, progress=False, env_kwargs={"max_steps": 200})
    out = tmp_path / "grid"
    argv = ["downstream.py", "--tasks", "Lift", "--methods", "flat_rl", "flat_il", "--seeds", "0", "1", "--frames", "0",
            "--demos", f"Lift={demos}", "--out", str(out), "--", "train=smoke", "env.max_steps=10", "eval.episodes=1",
            "bc.updates=3", f"data.root={tmp_path / 'datasets'}", "data.split.test_fraction=0.5", "threads=1"]
    real, calls = subprocess.run, []

    def interrupted(cmd, **kwargs):
        calls.append(next(a for a in cmd if a.startswith("run_dir=")))
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C while the second cell runs
        return real(cmd, **kwargs)

    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.setattr(bench.subprocess, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        bench.main()
    first = bench.cell_dir(out, "Lift", "flat_rl", 0) / "metrics.json"
    assert first.exists() and not (out / "table.md").exists()
    calls.clear()
    monkeypatch.setattr(bench.subprocess, "run", lambda cmd, **kw: calls.append(cmd) or real(cmd, **kw))
    bench.main()
    ran = [next(a for a in cmd if a.startswith("run_dir=")) for cmd in calls]
    assert ran == [f"run_dir={bench.cell_dir(out, 'Lift', m, s)}" for m, s in (("flat_rl", 1), ("flat_il", 0), ("flat_il", 1))]
    metrics = {(m, s): json.loads((bench.cell_dir(out, "Lift", m, s) / "metrics.json").read_text())
               for m in ("flat_rl", "flat_il") for s in (0, 1)}
    assert all(m["final"]["frames"] == 0 and len(m["history"]) == 1 for m in metrics.values())
    rewards = [metrics["flat_il", s]["final"]["eval/reward"] for s in (0, 1)]
    text = (out / "table.md").read_text()
    expected = f"{sum(rewards) / 2:.2f} ± {abs(rewards[0] - rewards[1]) / 2:.2f} (n=2)"
    assert "before RL" in text and rows(text)["Lift"].endswith(f"| {expected} \\| 0.00 ± 0.00 (n=2) |")
    assert "FAILED" not in capsys.readouterr().out
