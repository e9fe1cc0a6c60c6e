"""TVIModelConfig: one typed model description, its round trip, its checks and the Hydra factory."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from tvirl.checkpoint import convert_legacy_model, model_config
from tvirl.modules import (
    OptionLengths,
    TVIModelConfig,
    make_tvi_modules,
    model_config_from_hydra,
    option_lengths_from_data,
)
from tvirl.objectives import SegmentalTVILoss

META = {"observation_dim": 5, "action_dim": 3, "context_dim": 2, "num_tasks": 1,
        "train_statistics": {"action": {"std": [0.3, 0.4, 0.0]}}}


def test_round_trip_through_a_weights_only_checkpoint(tmp_path):
    config = TVIModelConfig(5, 3, hidden_size=8, num_layers=1, z_dim=2, option_lengths=OptionLengths(4, None),
                            low_level_phase=True, low_level_scale=0.1, estimator="reinforce")
    torch.save({"model": config.to_dict()}, tmp_path / "c.pt")
    stored = torch.load(tmp_path / "c.pt", weights_only=True)["model"]
    assert stored["option_lengths"] == {"min": 4, "max": None}
    assert TVIModelConfig.from_dict(stored) == config
    assert TVIModelConfig.from_dict({**stored, "option_lengths": [4, None]}) == config


def test_defaults_are_the_recipes_exact_estimator():
    config = TVIModelConfig(5, 3, action_rms=0.1)
    assert (config.hidden_size, config.num_layers, config.z_dim) == (64, 1, 16)
    assert config.option_lengths == OptionLengths(10, 26) and config.option_lengths.upper == 26
    assert OptionLengths(6, None).upper == 12
    assert config.estimator == "exact" and (config.kl_weight, config.option_cost) == (1.0, 0.0)
    with pytest.raises(ValueError, match="action_rms is required by the exact estimator"):
        TVIModelConfig(5, 3)
    with pytest.raises(ValueError, match="needs a maximum option length"):
        TVIModelConfig(5, 3, action_rms=0.1, option_lengths=OptionLengths(4, None))


@pytest.mark.parametrize("change, message", [
    ({"hidden": 8}, r"unknown keys \['hidden'\]"),
    ({"option_lengths": [5, 3]}, "max_length"),
    ({"option_lengths": {"min": 2, "long": 3}}, "'min' and 'max'"),
    ({"z_dim": 0}, "z_dim must be an int >= 1"),
    ({"num_layers": 2.0}, "num_layers must be an int"),
    ({"estimator": "magic"}, "estimator must be one of"),
    ({"low_level_scale": -1.0}, "low_level_scale must be a number > 0"),
    ({"min_scale": "1e-3"}, "min_scale must be a number > 0, got '1e-3'"),
    ({"low_level_phase": "yes"}, "low_level_phase must be a bool"),
    ({"segment_model": "lstm"}, "segment_model must be one of"),
    ({"num_primitives": 0}, "num_primitives must be an int >= 1"),
    ({"option_code": "weights"}, "option_code must be one of"),
    ({"amplitude_scale": -0.5}, "amplitude_scale must be a number >= 0"),
])
def test_from_dict_rejects_bad_values_by_name(change, message):
    with pytest.raises((ValueError, TypeError), match=message):
        TVIModelConfig.from_dict({"state_dim": 5, "action_dim": 3, "estimator": "reinforce", **change})


def test_from_dict_names_missing_dims():
    with pytest.raises(ValueError, match=r"missing required keys \['action_dim'\]"):
        TVIModelConfig.from_dict({"state_dim": 5})


def test_hydra_factory_nulls_mean_defaults_and_data_sets_the_option_length():
    cfg = OmegaConf.create({"model": {"hidden_size": 16, "num_layers": None, "option_length": [3, 9],
                                      "low_level_scale": None}, "data": {}})
    config = model_config_from_hydra(cfg, META)
    assert (config.state_dim, config.action_dim, config.context_dim, config.num_tasks) == (5, 3, 2, 0)
    assert config.hidden_size == 16 and config.num_layers == 1 and config.option_lengths == OptionLengths(3, 9)
    assert config.estimator == "exact" and config.action_rms == pytest.approx((0.25 / 3) ** 0.5)  # from the data
    cfg.data.option_length = [4, 7]
    assert model_config_from_hydra(cfg, {**META, "num_tasks": 3}).option_lengths == OptionLengths(4, 7)
    assert model_config_from_hydra(cfg, {**META, "num_tasks": 3}).num_tasks == 3
    cfg.model.layers = 2
    with pytest.raises(ValueError, match=r"unknown keys \['layers'\]"):
        model_config_from_hydra(cfg, META)


@pytest.mark.parametrize("steps, trajectories, window, expected", [
    (144039, 2000, 100, (5, 37)),   # the synthetic benchmark: 72 steps per demonstration
    (6500, 100, 100, (5, 33)),      # scripted Lift demos, 65 steps
    (32800, 200, 100, (7, 50)),     # PickPlaceCan, 164 steps, cut into 100-step windows
    (10, 2, None, (2, 4)),          # tiny demonstrations: at least [2, 4]
])
def test_auto_option_lengths_come_from_the_data(steps, trajectories, window, expected):
    meta = {**META, "num_transitions": steps, "num_trajectories": trajectories}
    assert option_lengths_from_data(meta, window) == OptionLengths(*expected)
    cfg = OmegaConf.create({"model": {"option_length": "auto"}, "data": {"max_length": window}})
    assert model_config_from_hydra(cfg, meta).option_lengths == OptionLengths(*expected)
    cfg.model.option_length = None  # null: the config's default
    assert model_config_from_hydra(cfg, meta).option_lengths == TVIModelConfig(1, 1, action_rms=1.0).option_lengths
    with pytest.raises(ValueError, match="set model.option_length"):
        option_lengths_from_data({"num_trajectories": 3})


def test_old_checkpoints_convert_and_unknown_ones_say_how():
    old = {"state_dim": 5, "action_dim": 3, "hidden": 8, "layers": 1, "z_dim": 2, "context_dim": 0,
           "num_tasks": 0, "min_length": 3, "max_length": None}
    config = model_config({"modules": {}, "config": {"model": old}})
    assert (config.hidden_size, config.num_layers, config.option_lengths) == (8, 1, OptionLengths(3, None))
    assert convert_legacy_model({"state_dim": 5, "action_dim": 3})["option_lengths"] == {"min": 12, "max": 16}
    with pytest.raises(ValueError, match=r"unknown keys \['width'\].*convert_legacy_model maps"):
        model_config({"modules": {}, "config": {"model": {**old, "width": 3}}})
    with pytest.raises(ValueError, match="another tvirl version"):
        model_config({"modules": {}, "config": {"model": {**TVIModelConfig(5, 3, action_rms=0.1).to_dict(), "exact_terms": 2}}})
    with pytest.raises(ValueError, match="not a TVI checkpoint"):
        model_config({"config": {}})


def test_the_config_builds_the_modules_it_describes():
    config = TVIModelConfig(5, 3, hidden_size=8, num_layers=2, z_dim=4, context_dim=2, num_tasks=3,
                            task_embedding_dim=5, low_level_phase=True, estimator="reinforce")
    q, pi, eta = make_tvi_modules(config)
    assert q.encoder.hidden_size == 8 and len(q.encoder.forward_layers) == 2 and pi.z_dim == eta.z_dim == 4
    assert eta.module[0].module.embedding_dim == 5
    assert pi.phase_horizon == 26
    with pytest.raises(TypeError, match="TVIModelConfig"):
        make_tvi_modules(dataclasses.asdict(config))


def test_a_path_code_sizes_eta_to_the_path_weights_and_needs_primitives():
    config = TVIModelConfig(5, 3, hidden_size=8, action_rms=0.1, option_lengths=OptionLengths(3, 6), basis_degree=4,
                            option_code="path")
    posterior, _, eta = make_tvi_modules(config)
    assert posterior.decoder.code == "path" and eta.z_dim == posterior.decoder.code_dim == 4 * 3 + 1
    obs = torch.randn(2, 12, 5)
    batch = TensorDict({"observation": obs, "action": torch.randn(2, 12, 3) * 0.1,
                        ("collector", "mask"): torch.arange(12)[None] < torch.tensor([[12], [8]])}, [2, 12])
    out = SegmentalTVILoss(posterior, eta)(batch)  # η clones the MAP options' path codes
    assert torch.isfinite(out["loss_high_level"]) and float(out["loss_high_level"]) != 0.0
    found = posterior(batch.copy())
    assert found.get(posterior.option_z_key).shape == (2, 12, 13) and found.get(("option", "type")).shape == (2, 12)
    with pytest.raises(ValueError, match="option_code=path needs segment_model=primitives"):
        TVIModelConfig(5, 3, action_rms=0.1, segment_model="amortised", option_code="path")


def option_gaps(b: torch.Tensor) -> torch.Tensor:
    """Lengths of the complete options of one row of start flags."""
    return torch.diff(torch.nonzero(b).flatten())


@pytest.mark.parametrize("lengths", [(3, 5), (6, 10)])
def test_the_option_length_travels_from_the_config_alone(lengths):
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from tvirl.objectives import SkillVAELoss, TVILoss
    from tvirl.rl import PI_DELTA, HierarchicalActor, JointSpaceMap

    torch.manual_seed(0)
    config = TVIModelConfig(4, 4, hidden_size=8, num_layers=1, z_dim=2, low_level_phase=True,
                            option_lengths=OptionLengths(*lengths), estimator="reinforce")
    q, pi, eta = make_tvi_modules(config)
    lo, hi = lengths
    assert q.option_lengths == eta.option_lengths == config.option_lengths and pi.phase_horizon == hi
    B, T = 6, 30  # full rows of 30 steps: lo <= valid steps / option starts <= hi
    batch = TensorDict({"observation": torch.randn(B, T, 4), "action": torch.randn(B, T, 4),
                        ("collector", "mask"): torch.ones(B, T, dtype=torch.bool)}, [B, T])
    with set_exploration_type(ExplorationType.RANDOM):
        b = q(batch.clone())["option", "b"]
    assert all(((option_gaps(row) >= lo) & (option_gaps(row) <= hi)).all() for row in b)
    joint = TVILoss(q, pi, eta)(batch.clone())
    assert lo <= float(joint["mean_option_length"]) <= hi
    pretrain = SkillVAELoss(q, pi)
    assert pretrain.segment_length == (lo, hi) and lo <= float(pretrain(batch.clone())["mean_segment_length"]) <= hi

    _, pi, eta = make_tvi_modules(config, action_key=PI_DELTA)
    actor = HierarchicalActor(eta, pi, JointSpaceMap.identity(state_dim=4, control_freq=20, max_joint_velocity=1.0))
    assert actor.option_lengths == config.option_lengths
    td = actor.make_tensordict_primer().primers.zero((B,))
    starts = []
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(T):
            td.update({"observation": torch.randn(B, 4), "prev_action": torch.randn(B, 4)})
            td = actor(td)
            starts.append(td["option", "b"].clone())
            td = td["next"].clone()
    starts = torch.stack(starts, 1)
    assert all(((option_gaps(row) >= lo) & (option_gaps(row) <= hi)).all() for row in starts)
    assert any((option_gaps(row) < hi).any() for row in starts)  # not only forced starts: free ones too
