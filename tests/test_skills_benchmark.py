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


def test_transitions_are_tabulated_per_seed_where_the_data_names_its_phases(benchmark_script, tmp_path):
    skills = benchmark_script("skills")
    for config, seed, found in (("cut", 0, 1.0), ("cut", 1, 0.5), ("plain", 0, 0.0)):
        run = tmp_path / config / f"seed{seed}"
        run.mkdir(parents=True)
        (run / "metrics.json").write_text(json.dumps({"boundary_by_transition": {"tolerance": 2, "false_starts": {"reach": 2 * seed},
            "transitions": {"reach -> grasp": {"count": 20, "found": 1.0, "median_offset": 0.0},
                            "release -> retreat": {"count": 20, "found": found, "median_offset": 8.0 * (found - 1)}}}}))
    rows = {tuple(c.strip() for c in line.strip("|").split("|")[:2]): [c.strip() for c in line.strip("|").split("|")]
            for line in skills.transition_table(tmp_path).splitlines()[2:]}
    assert rows[("cut", "release -> retreat")][2:] == ["0.75", "1.00 / 0.50", "+0 / -4"]
    assert rows[("cut", "false starts (mean over seeds)")][2] == "reach 1"
    assert rows[("plain", "release -> retreat")][2] == "0.00" and rows[("plain", "reach -> grasp")][2] == "1.00"
    assert skills.plot_transitions(tmp_path).is_file()
    empty = tmp_path / "synthetic"
    (empty / "default" / "seed0").mkdir(parents=True)
    (empty / "default" / "seed0" / "metrics.json").write_text("{}")  # no named phases: no table, no figure
    assert skills.transition_table(empty) == "" and skills.plot_transitions(empty) is None
