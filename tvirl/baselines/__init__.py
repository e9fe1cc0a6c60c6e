"""Reconstruction baselines behind one interface: flat DMP, hierarchical DMP, flat VAE, and TVI."""

from tvirl.baselines.base import (
    Reconstruction,
    ReconstructionBaseline,
    check_trajectories,
    reconstruct_all,
    reconstruction_mse,
    score_methods,
)
from tvirl.baselines.dmp import DMP, DMPParameters, FlatDMP
from tvirl.baselines.flat_vae import FlatVAE
from tvirl.baselines.hdmp import HierarchicalDMP, changepoint_score, find_changepoints
from tvirl.baselines.tvi_adapter import TVIReconstruction, states_to_batch

__all__ = [
    "DMP",
    "DMPParameters",
    "FlatDMP",
    "FlatVAE",
    "HierarchicalDMP",
    "Reconstruction",
    "ReconstructionBaseline",
    "TVIReconstruction",
    "changepoint_score",
    "check_trajectories",
    "find_changepoints",
    "reconstruct_all",
    "reconstruction_mse",
    "score_methods",
    "states_to_batch",
]
