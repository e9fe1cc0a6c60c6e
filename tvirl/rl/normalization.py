"""Units adapter between the offline dataset and the robosuite env.

TVI modules work in the dataset's units: the observation went through the fitted
preprocessing (e.g. ``normalize``; each step gives its affine map) and actions are state differences
``a_t = s_{t+1} - s_t`` in those normalised units. The env takes joint-velocity commands in
[-1, 1]. :class:`JointSpaceMap` holds the composed affine observation map and the
state-difference → command gains derived from ``control_freq`` and ``max_joint_velocity``:

* arm joint j:  Δq_j = a_j · σ_j  (rad per step),  v_j = Δq_j · control_freq  (rad/s),
  command_j = v_j / max_joint_velocity, i.e. ``gain_j = σ_j · control_freq / max_joint_velocity``;
* gripper:      Δg = a_g · σ_g · (high − low) / 2 (change of the env's gripper value per step),
  command_g = Δg / ``gripper_step`` (robosuite's gripper driver only uses the command's sign).

Every actor ends with :class:`DeltaToCommand` (:func:`soft_clip` of ``gain · a``: exactly linear
up to 0.9 of the bounds, then saturating smoothly; a plain tanh compressed every command — 0.8
became 0.66 — and replaying PickPlaceCan demonstrations through it failed 8/8), so all methods
act in the same units.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import ObservationNorm

from tvirl.data.transforms import actions_are_state_differences, observation_affine

ARM_DOF = 7


@dataclass(frozen=True)
class JointSpaceMap:
    """``normalised = (raw - obs_loc) / obs_scale``; ``command = soft_clip(gain * delta)``, with
    gripper commands below ``gripper_deadband`` in magnitude sent as 0 (see :class:`DeltaToCommand`)."""

    obs_loc: torch.Tensor
    obs_scale: torch.Tensor
    gain: torch.Tensor
    gripper_deadband: float = 0.0

    @classmethod
    def from_preprocessing(
        cls,
        fitted: list[dict],
        *,
        state_dim: int,
        control_freq: float,
        max_joint_velocity: float,
        gripper_step: float = 0.1,
    ) -> JointSpaceMap:
        """Compose a dataset's fitted preprocessing list (its metadata ``preprocessing``): each
        step gives its own affine map of the state (:meth:`tvirl.data.transforms.Preprocess.affine`);
        a step without one (e.g. ``downsample``, a change of time base) is refused, and so are
        actions that are not state differences."""
        affine = observation_affine(fitted, state_dim)
        if fitted and not actions_are_state_differences(fitted):
            raise ValueError("the dataset's actions are not state differences (state_difference_actions last)")
        loc = torch.as_tensor(affine.loc, dtype=torch.float64)
        scale = torch.as_tensor(affine.scale, dtype=torch.float64)  # normalised = (raw - loc) / scale
        gain = scale * control_freq / max_joint_velocity
        gain[ARM_DOF:] = scale[ARM_DOF:] / gripper_step
        f32 = torch.get_default_dtype()
        return cls(loc.to(f32), scale.to(f32), gain.to(f32))

    @classmethod
    def identity(
        cls, *, state_dim: int, control_freq: float, max_joint_velocity: float, gripper_step: float = 0.1
    ) -> JointSpaceMap:
        """Raw env units (no dataset): actions are raw state differences per step."""
        return cls.from_preprocessing(
            [], state_dim=state_dim, control_freq=control_freq,
            max_joint_velocity=max_joint_velocity, gripper_step=gripper_step,
        )

    def observation_norm(self, key: NestedKey = "observation") -> ObservationNorm:
        """The env transform that puts observations in the dataset's normalised units."""
        return ObservationNorm(loc=self.obs_loc.clone(), scale=self.obs_scale.clone(), in_keys=[key],
                               standard_normal=True)

    def delta_to_command(self, delta: torch.Tensor) -> torch.Tensor:
        """The env command of a normalised state difference (what :class:`DeltaToCommand` writes)."""
        return _Tanh(self.gain.to(delta), self.gripper_deadband)(delta)

    def command_to_delta(self, command: torch.Tensor) -> torch.Tensor:
        """Inverse of :class:`DeltaToCommand` without its deadband (for demonstrations and tests)."""
        command = command.clamp(-1 + 1e-6, 1 - 1e-6)
        width = 1.0 - KNEE
        inner = ((command.abs() - KNEE) / width).clamp(0.0, 1 - 1e-6)
        tail = torch.sign(command) * (KNEE + width * torch.atanh(inner))
        return torch.where(command.abs() <= KNEE, command, tail) / self.gain.to(command)


KNEE = 0.9


def soft_clip(x: torch.Tensor, knee: float = KNEE) -> torch.Tensor:
    """Identity on [-knee, knee], then a tanh that reaches ±1 smoothly (slope 1 at the knee):
    commands equal the demonstrated velocity over the whole working range, and the gradient
    never vanishes abruptly as with a clip."""
    width = 1.0 - knee
    tail = torch.sign(x) * (knee + width * torch.tanh((x.abs() - knee) / width))
    return torch.where(x.abs() <= knee, x, tail)


class _Tanh(nn.Module):
    def __init__(self, gain: torch.Tensor, gripper_deadband: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("gain", gain.clone())
        self.gripper_deadband = float(gripper_deadband)

    def forward(self, delta: torch.Tensor) -> torch.Tensor:
        command = soft_clip(delta * self.gain)
        if self.gripper_deadband > 0 and command.shape[-1] > ARM_DOF:
            grip = command[..., ARM_DOF:]
            command = torch.cat([command[..., :ARM_DOF], grip * (grip.abs() >= self.gripper_deadband)], -1)
        return command


class DeltaToCommand(TensorDictModule):
    """Writes the env command ``action_key`` from a normalised state difference ``delta_key``.

    robosuite's gripper driver moves its target a fixed step per control step in the direction
    of ``sign(command)`` and holds it only for an exact 0; a tanh is never 0, so a predicted
    "no change" of the gripper with the slightest error would open or close it at full rate.
    Gripper commands below ``joint_map.gripper_deadband`` (a change of the gripper value under
    ``gripper_deadband · gripper_step`` per step) are therefore sent as 0: hold.
    """

    def __init__(self, joint_map: JointSpaceMap, delta_key: NestedKey, action_key: NestedKey = "action") -> None:
        super().__init__(_Tanh(joint_map.gain, joint_map.gripper_deadband), in_keys=[delta_key], out_keys=[action_key])


class Affine(nn.Module):
    """Per-dimension affine map held in buffers (identity until :meth:`set`):
    ``(x - loc) / scale`` (standardise an input) or, with ``inverse=True``, ``loc + scale * x``
    (map a standardised output back to data units)."""

    def __init__(self, dim: int, inverse: bool = False) -> None:
        super().__init__()
        self.inverse = inverse
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    def set(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        """Copy in statistics; scales at or below 1e-6 (constant dims) become 1."""
        scale = torch.as_tensor(scale, dtype=self.scale.dtype)
        self.loc.copy_(torch.as_tensor(loc, dtype=self.loc.dtype))
        self.scale.copy_(torch.where(scale > 1e-6, scale, torch.ones_like(scale)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.loc + self.scale * x if self.inverse else (x - self.loc) / self.scale
