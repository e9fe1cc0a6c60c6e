"""Training loops built from tvirl's data, modules and objectives."""

from tvirl.trainers.distributed import (
    DistributedTVITrainer,
    RankFailureError,
    World,
    init_world,
    loss_state_buffers,
    sampling_seed,
)
from tvirl.trainers.tvi import NonFiniteLossError, SetCoefficient, TVITrainer
from tvirl.trainers.type_moves import TypeCutting, TypeMerging, TypeMove, TypeSplitting

__all__ = ["DistributedTVITrainer", "NonFiniteLossError", "RankFailureError", "SetCoefficient", "TVITrainer",
           "TypeCutting", "TypeMerging", "TypeMove", "TypeSplitting", "World", "init_world", "loss_state_buffers", "sampling_seed"]
