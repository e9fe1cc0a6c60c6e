"""Shared fixtures: a temporary data root and the path of the real files in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

SYNTHETIC_SMALL = {
    "source": "synthetic",
    "name": "synthetic_small",
    "params": {"num_trajectories": 40, "state_dim": 8, "skills_per_trajectory": [3, 4],
               "skill_duration": [12, 20], "observation_noise": 0.0, "seed": 0},
    "preprocessing": [{"name": "normalize"}, {"name": "state_difference_actions"}],
    "split": {"test_fraction": 0.2, "seed": 0},
}


@pytest.fixture
def data_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty data root, also set as $TVIRL_DATA_ROOT so nothing touches ~/.cache."""
    root = tmp_path / "datasets"
    monkeypatch.setenv("TVIRL_DATA_ROOT", str(root))
    return root


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA
