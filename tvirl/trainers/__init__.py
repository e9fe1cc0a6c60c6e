"""Training loops built from tvirl's data, modules and objectives."""

from tvirl.trainers.tvi import NonFiniteLossError, SetCoefficient, TVITrainer

__all__ = ["NonFiniteLossError", "SetCoefficient", "TVITrainer"]
