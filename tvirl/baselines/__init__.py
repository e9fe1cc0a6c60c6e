"""Reconstruction baselines behind one interface: flat DMP, hierarchical DMP (and the flat VAE)."""

from tvirl.baselines.base import (
    Reconstruction,
    ReconstructionBaseline,
    check_trajectories,
    reconstruct_all,
    reconstruction_mse,
    score_methods,
)
from tvirl.baselines.dmp import DMP, DMPParameters, FlatDMP
from tvirl.baselines.hdmp import HierarchicalDMP, changepoint_score, find_changepoints

__all__ = [
    "DMP",
    "DMPParameters",
    "FlatDMP",
    "HierarchicalDMP",
    "Reconstruction",
    "ReconstructionBaseline",
    "changepoint_score",
    "check_trajectories",
    "find_changepoints",
    "reconstruct_all",
    "reconstruction_mse",
    "score_methods",
]
