"""Shared fixtures: a temporary data root, the path of the real files in ../shared/data, and a
loader of the scripts in benchmarks/."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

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


@pytest.fixture(scope="session")
def benchmark_script():
    """``benchmark_script("downstream")`` imports ``benchmarks/downstream.py`` (scripts, not a package)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(f"benchmark_{name}", ROOT / "benchmarks" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
