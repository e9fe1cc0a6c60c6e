"""The MIME reader: dict-per-line joint angles, gripper files, 16-dim Baxter state, task ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.mime import MIME_JOINTS
from tvirl.data.sources import read_source

ORDER = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")


def write_demo(folder: Path, angles: np.ndarray, left: np.ndarray, right: np.ndarray) -> None:
    """One MIME demo folder; dict keys deliberately in a shuffled order, plus head/torso keys."""
    folder.mkdir(parents=True)
    lines = []
    for row in angles:
        entries = {
            f"{side}_{j}": row[s * 7 + i]
            for s, side in enumerate(("left", "right"))
            for i, j in enumerate(ORDER)
        }
        keys = sorted(entries, reverse=True)
        body = ", ".join(f"'{k}': {entries[k]!r}" for k in keys)
        lines.append("{'head_pan': 0.01, " + body + ", 'torso_t0': -12}")
    (folder / "joint_angles.txt").write_text("\n".join(lines) + "\n")
    (folder / "left_gripper.txt").write_text("\n".join(str(v) for v in left) + "\n")
    (folder / "right_gripper.txt").write_text("\n".join(str(v) for v in right) + "\n")


def test_mime_parsing_and_tasks(tmp_path):
    rng = np.random.default_rng(0)
    truth = {}
    for task, demo, n in (("1_Pouring", "demo_2", 4), ("1_Pouring", "demo_10", 5), ("12_Stacking", "d1", 3)):
        angles, left, right = rng.normal(size=(n, 14)), rng.uniform(0, 100, n), rng.uniform(0, 100, n)
        write_demo(tmp_path / task / demo, angles, left, right)
        truth[(task, demo)] = np.concatenate([angles, left[:, None], right[:, None]], axis=1)
    out = read_source("mime", path=str(tmp_path))
    assert [Path(t.source).name for t in out.trajectories] == ["demo_2", "demo_10", "d1"]
    assert [t.task for t in out.trajectories] == [1, 1, 12]
    assert out.info["task_names"] == {"1": "1_Pouring", "12": "12_Stacking"}
    assert (
        out.info["observation_names"][:2] == ["left_s0", "left_s1"]
        and len(out.info["observation_names"]) == 16
    )
    np.testing.assert_allclose(out.trajectories[1].observation, truth[("1_Pouring", "demo_10")], rtol=1e-6)
    np.testing.assert_allclose(out.trajectories[2].observation, truth[("12_Stacking", "d1")], rtol=1e-6)
    assert list(MIME_JOINTS[7:9]) == ["right_s0", "right_s1"]
    single = read_source("mime", path=str(tmp_path / "1_Pouring" / "demo_2"))
    assert len(single.trajectories) == 1


def _demo(tmp_path: Path, n: int = 3) -> Path:
    folder = tmp_path / "Task" / "demo"
    write_demo(folder, np.zeros((n, 14)), np.ones(n), np.ones(n))
    return folder


@pytest.mark.parametrize(
    "line, message",
    [
        ("[1, 2, 3]", r"line 2: got a list; expected a dict of joint name -> angle"),
        ("{'left_s0': 'up'}", r"line 2: field 'left_s0' is 'up'; expected a number"),
        ("__import__('os').system('true')", r"line 2: not a Python dict literal"),
        ("{'left_s0': 0.1}", r"line 2: missing joint field\(s\) \['left_s1'"),
        ("{1: 0.5}", r"line 2: key 1 is not a joint name string"),
        ("{'left_s0': True}", r"line 2: field 'left_s0' is True; expected a number"),
    ],
)
def test_mime_bad_lines(tmp_path, line, message):
    folder = _demo(tmp_path)
    lines = (folder / "joint_angles.txt").read_text().splitlines()
    lines[1] = line
    (folder / "joint_angles.txt").write_text("\n".join(lines))
    with pytest.raises(DataValidationError, match=r"joint_angles.txt: " + message):
        read_source("mime", path=str(tmp_path))


def test_mime_lengths_nan_and_skip(tmp_path):
    folder = _demo(tmp_path)
    (folder / "left_gripper.txt").write_text("1\n2\n")
    with pytest.raises(DataValidationError, match=r"demo: .* have \[3, 2, 3\] lines; expected equal"):
        read_source("mime", path=str(tmp_path))
    out = read_source("mime", path=str(tmp_path), truncate_to_shortest=True)
    assert out.trajectories[0].observation.shape == (2, 16)
    (folder / "left_gripper.txt").write_text("1\nnan\n3\n")
    with pytest.raises(
        DataValidationError, match=r"demo: field 'observation' has a non-finite value .* \(1, 14\)"
    ):
        read_source("mime", path=str(tmp_path))
    write_demo(tmp_path / "Task" / "good", np.zeros((4, 14)), np.ones(4), np.ones(4))
    with pytest.warns(UserWarning, match="skipping bad demonstration"):
        out = read_source("mime", path=str(tmp_path), strict=False)
    assert [Path(t.source).name for t in out.trajectories] == ["good"] and len(out.skipped) == 1
    (folder / "left_gripper.txt").write_text("1\nopen\n3\n")
    with pytest.raises(DataValidationError, match=r"left_gripper.txt: line 2: 'open' is not a number"):
        read_source("mime", path=str(tmp_path))
