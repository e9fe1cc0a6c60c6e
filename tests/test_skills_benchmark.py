"""benchmarks/skills.py: the table is built from finished runs (mean ± std over seeds)."""

from __future__ import annotations

import json


def test_table_summarises_finished_seeds_only(benchmark_script, tmp_path):
    skills = benchmark_script("skills")
    for seed, f1 in ((0, 0.8), (1, 0.6)):
        run = tmp_path / "default" / f"seed{seed}"
        run.mkdir(parents=True)
        (run / "metrics.json").write_text(json.dumps({
            "boundary_f1_by_tolerance": {"2": f1, "5": 0.9}, "boundary_offset_quartiles": [-1, 0, 1],
            "options_per_trajectory": 4.0, "nmi": 0.5, "ari": 0.3, "reconstruction_mse": 0.1,
            "train_minutes": 12.0}))
    (tmp_path / "default" / "seed2").mkdir()  # unfinished: no metrics.json
    table = skills.table(tmp_path)
    row = next(line for line in table.splitlines() if line.startswith("| default"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "2" and cells[2] == "0.700 ± 0.100" and cells[3] == "0.900 ± 0.000"
    assert cells[9] == "—"  # no η rollout metrics in these runs
    skills.main(["--out", str(tmp_path), "--table-only"])  # runs nothing, prints the table
