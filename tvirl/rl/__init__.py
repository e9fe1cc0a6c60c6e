"""Downstream RL with learned skills: units adapters, actors, critics, the sequence DDPG loss,
initialisations, evaluation."""

from tvirl.rl.actors import (
    FLAT_DELTA,
    PI_DELTA,
    DeterministicActor,
    FlatActor,
    HierarchicalActor,
)
from tvirl.rl.bc import (
    ExpertTargets,
    GripperTargets,
    add_input_noise,
    bc_loss,
    behaviour_clone,
    demo_statistics,
    has_expert_actions,
    input_noise_scales,
    prepare_demo_batch,
    random_windows,
)
from tvirl.rl.collection import CollectorWorkerError, batches, make_collector, require_ray
from tvirl.rl.critics import make_critic
from tvirl.rl.evaluation import Evaluator, saturated_fraction
from tvirl.rl.loss import SequenceDDPGLoss
from tvirl.rl.normalization import ARM_DOF, DeltaToCommand, JointSpaceMap
from tvirl.rl.option_goals import OptionGoals
from tvirl.rl.segmental_actor import PLAN, OptionTracker, SegmentalActor, tracking_gains
from tvirl.rl.skill_actor import OPTION_INPUTS, OptionInputs, SkillActor, clone_skill_policy, demo_option_inputs
from tvirl.rl.transforms import PreviousStateDifference
from tvirl.rl.tvi_init import (
    EnvSignature,
    IncompatibleCheckpointError,
    TVIInit,
    check_dataset,
    load_tvi_init,
)

__all__ = [
    "ARM_DOF", "CollectorWorkerError", "FLAT_DELTA", "PI_DELTA", "DeltaToCommand", "DeterministicActor", "EnvSignature", "Evaluator", "ExpertTargets",
    "FlatActor", "GripperTargets", "HierarchicalActor", "IncompatibleCheckpointError", "JointSpaceMap", "OPTION_INPUTS", "OptionGoals",
    "OptionInputs", "OptionTracker", "PLAN",
    "PreviousStateDifference", "SegmentalActor", "SkillActor",
    "SequenceDDPGLoss", "TVIInit",
    "add_input_noise", "batches", "bc_loss", "behaviour_clone", "check_dataset", "clone_skill_policy", "demo_option_inputs", "demo_statistics", "has_expert_actions", "input_noise_scales",
    "load_tvi_init", "make_collector", "make_critic", "prepare_demo_batch", "random_windows", "require_ray", "saturated_fraction",
    "tracking_gains",
]
