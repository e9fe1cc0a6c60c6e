"""What a finished tvi_offline run prints: the metric table and its per-transition block."""

from __future__ import annotations

import numpy as np

from tvirl.eval.report import metric_table
from tvirl.eval.segmentation import boundaries_by_transition, boundaries_from_labels


def test_metric_table_prints_each_transition_and_the_false_starts_once():
    ids = np.repeat([0, 1, 2], [10, 12, 12])
    report = boundaries_by_transition([[4, 10, 29], [11, 29]], [boundaries_from_labels(ids)] * 2, [ids, ids],
                                      names=["reach", "grasp", "lift"])
    text = metric_table({"boundary_f1": 0.5, "boundary_by_transition": report})
    lines = text.splitlines()
    assert lines[2].startswith("boundary_f1") and "0.5" in lines[2]
    assert "boundary_by_transition." not in text  # not flattened into rows
    assert "  reach -> grasp  2/2 found, median offset +0.5" in lines
    assert "  grasp -> lift   0/2 found, median offset +7" in lines
    assert lines[-1] == "false starts by the true skill they fall in: lift 2, reach 1"
