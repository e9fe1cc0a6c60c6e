"""TorchRL LossModules of tvirl: the TVI objective (exact segmental or REINFORCE) and the
segment-VAE pretraining of π."""

from tvirl.objectives.segmental import SegmentalTVILoss
from tvirl.objectives.skill_vae import SkillVAELoss, random_segment_starts
from tvirl.objectives.tvi import TVILoss
from tvirl.objectives.utils import LearnedBaseline, RunningBaseline, reinforce_loss

__all__ = [
    "LearnedBaseline",
    "RunningBaseline",
    "SegmentalTVILoss",
    "SkillVAELoss",
    "TVILoss",
    "random_segment_starts",
    "reinforce_loss",
]
