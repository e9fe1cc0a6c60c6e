"""η → the closed-loop skill policy (tvirl.rl.SkillActor): what π reads, the demos' codes from q,
cloning, the recurrent-mode replay DDPG uses, and the hier_ddpg recipe with ``tvi_actor.low_level=skill``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import set_recurrent_mode

from tvirl.data.sampler import TrajectoryBatcher
from tvirl.envs import RobosuiteEnv
from tvirl.modules import TVIModelConfig, make_tvi_modules
from tvirl.modules.hierarchical import PreviousStepInputs
from tvirl.modules.options import OptionLengths
from tvirl.rl import (FLAT_DELTA, OPTION_INPUTS, JointSpaceMap, SegmentalActor, SkillActor, clone_skill_policy,
                      demo_option_inputs)
from tvirl.rl import check_dataset, load_tvi_init

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from hier_ddpg import run  # noqa: E402
from hier_ddpg_utils import check_config, demo_dataset, env_kwargs, env_signature, make_models  # noqa: E402
from lift_runs import ddpg_config, train_lift_tvi  # noqa: E402

STATE, CONTEXT, OBJECTS, LENGTHS = 8, 5, range(2, 5), (3, 6)


def tiny(**kw):
    torch.manual_seed(0)
    config = TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=4,
                            option_lengths=OptionLengths(*LENGTHS), context_dim=CONTEXT)
    q, pi, eta = make_tvi_modules(config)
    joint_map = JointSpaceMap.identity(state_dim=STATE, control_freq=20, max_joint_velocity=1.0)
    return q, SkillActor(eta, pi, joint_map, OBJECTS, hidden_size=8, num_layers=1, **kw)


def play(actor: SkillActor, steps: int, batch: int = 3) -> list[TensorDict]:
    """``steps`` actor steps, each next state the observed one plus the commanded change."""
    td = TensorDict({"observation": torch.randn(batch, STATE), "prev_action": torch.zeros(batch, STATE),
                     "context": torch.randn(batch, CONTEXT)}, [batch])
    for key, spec in actor.make_tensordict_primer().primers.items(True, True):
        td.set(key, spec.expand(batch, *spec.shape).zero())
    out = []
    g = torch.Generator().manual_seed(1)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(steps):
            td = actor(td)
            out.append(td.clone())
            s_next = td.get("observation") + 0.9 * td.get(FLAT_DELTA)
            td.set(("next", "observation"), s_next)
            td.set(("next", "prev_action"), s_next - td.get("observation"))
            td.set(("next", "context"), td.get("context") + 0.1 * torch.randn(batch, CONTEXT, generator=g))
            td = step_mdp(td, keep_other=True)
    return out


def spread_lengths(actor: SkillActor) -> None:
    """An untrained η plans ~one length: give its codes' length entry a spread."""
    g = torch.Generator().manual_seed(0)

    def hook(module, args, td):
        loc = td.get(("eta", "z_loc")).clone()
        loc[..., -1] = torch.rand(loc.shape[:-1], generator=g)
        td.set(("eta", "z_loc"), loc)

    actor.high_level.register_forward_hook(hook)


def test_pi_reads_the_object_state_the_option_in_force_and_its_phase():
    _, actor = tiny()
    spread_lengths(actor)
    steps = play(actor, 30)
    inputs = torch.stack([td.get(OPTION_INPUTS) for td in steps], 1)                 # [B, T, 3 + z + 1]
    starts = torch.stack([td.get(("option", "b")) for td in steps], 1)
    codes = torch.stack([td.get(("option", "z")) for td in steps], 1)
    context = torch.stack([td.get("context") for td in steps], 1)
    assert inputs.shape[-1] == len(OBJECTS) + actor.high_level.z_dim + 1
    torch.testing.assert_close(inputs[..., :3], context[..., 2:])                  # the object entries only
    torch.testing.assert_close(inputs[..., 3:-1], codes)                           # the option in force
    planned = actor.option_inputs.decoder.planned_length(codes)
    for row in range(starts.shape[0]):
        at = starts[row].nonzero().flatten().tolist()
        assert at[0] == 0 and len(at) > 3
        for i, j in zip(at, at[1:]):
            assert j - i == int(planned[row, i])                                    # options last their plan
            assert torch.equal(codes[row, i:j], codes[row, i].expand(j - i, -1))   # and keep their code
            phase = torch.arange(j - i) / planned[row, i]
            torch.testing.assert_close(inputs[row, i:j, -1], phase.float())        # 0 at the start, k / L after
    fixed = torch.full((actor.high_level.z_dim,), 0.5)
    actor.option_inputs.fixed_code = fixed
    steps = play(actor, 30)
    again = torch.stack([td.get(OPTION_INPUTS) for td in steps], 1)
    assert torch.equal(again[..., 3:-1], fixed.expand_as(again[..., 3:-1]))        # the ablation's code ...
    codes = torch.stack([td.get(("option", "z")) for td in steps], 1)
    at = torch.stack([td.get(("option", "b")) for td in steps], 1)[0].nonzero().flatten().tolist()
    for i, j in zip(at, at[1:]):                                                    # ... the phase of η's options
        planned = int(actor.option_inputs.decoder.planned_length(codes[0, i]))
        assert j - i == planned and planned != 0
        torch.testing.assert_close(again[0, i:j, -1], (torch.arange(j - i) / planned).float())


def test_demo_inputs_are_qs_map_options_with_their_age():
    q, actor = tiny()
    B, T = 4, 20
    batch = TensorDict({"observation": torch.randn(B, T, STATE).cumsum(1), "action": 0.1 * torch.randn(B, T, STATE),
                        "context": torch.randn(B, T, CONTEXT),
                        ("collector", "mask"): torch.ones(B, T, dtype=torch.bool)}, [B, T])
    inputs = demo_option_inputs(batch, q, actor.option_inputs.decoder, actor.option_inputs.object_dims)
    assert "option" not in batch.keys()                                              # the demos are left as they were
    td = batch.clone()
    q.eval()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        q(td)
    starts, codes = td.get(q.option_b_key).bool(), td.get(q.option_z_key)
    torch.testing.assert_close(inputs[..., 3:-1], codes)
    assert torch.equal(inputs[..., -1][starts], torch.zeros(int(starts.sum())))
    lengths = actor.option_inputs.decoder.planned_length(codes)
    at = starts[0].nonzero().flatten().tolist() + [T]
    for i, j in zip(at, at[1:]):
        torch.testing.assert_close(inputs[0, i:j, -1], (torch.arange(j - i) / lengths[0, i]).clamp_max(1).float())
    # with η: its mean code at each of q's starts, teacher-forced on q's options, held over the option
    eta = actor.high_level
    with_eta = demo_option_inputs(batch, q, actor.option_inputs.decoder, actor.option_inputs.object_dims, eta)
    forced = td.clone()
    PreviousStepInputs(option_b_key=eta.option_b_key, option_z_key=eta.option_z_key)(forced)
    with torch.no_grad(), set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        loc = eta(forced.exclude(eta.option_b_key, eta.option_z_key)).get(eta.z_loc_key)
    for i, j in zip(at, at[1:]):
        torch.testing.assert_close(with_eta[0, i:j, 3:-1], loc[0, i].expand(j - i, -1))
    assert not torch.allclose(with_eta[..., 3:-1], inputs[..., 3:-1])  # η's codes are not q's


def test_recurrent_mode_replays_the_step_by_step_rollout_from_its_stored_state_with_gradients():
    _, actor = tiny()
    record = torch.stack(play(actor, 14, batch=2), 1)[:, 5:13]  # a slice that starts inside an option
    starts = record.get(("option", "b"))
    assert not starts[:, 0].any() and starts[:, 1:].any(-1).all()  # ... and holds a new one
    inputs = record.select("observation", "prev_action", "context", "is_init", strict=False).clone()
    inputs.update(record.select(("option", "prev_z"), ("option", "prev_b"), ("option", "steps"), "recurrent_state"))
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(inputs)
    assert torch.equal(out.get(("option", "b")), record.get(("option", "b")))
    torch.testing.assert_close(out.get(FLAT_DELTA), record.get(FLAT_DELTA), atol=1e-5, rtol=1e-5)
    out.get("action").pow(2).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.low_level.parameters())


def test_skill_actor_needs_codes_that_plan_their_length():
    config = TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=4, segment_model="amortised",
                            option_lengths=OptionLengths(*LENGTHS), context_dim=CONTEXT)
    _, pi, eta = make_tvi_modules(config)
    joint_map = JointSpaceMap.identity(state_dim=STATE, control_freq=20, max_joint_velocity=1.0)
    with pytest.raises(ValueError, match="hold no option length"):
        SkillActor(eta, pi, joint_map, OBJECTS, hidden_size=8, num_layers=1)


def test_freezing_the_high_level_is_refused_for_a_flat_method(tmp_path: Path):
    with pytest.raises(ValueError, match="freezes η: it needs a hierarchical method, not flat_rl"):
        check_config(ddpg_config(tmp_path / "flat", "method=flat_rl", "optim.freeze_high_level=true"))


# ------------------------------------------------------------------ a tiny exact checkpoint on Lift
@pytest.fixture(scope="module")
def exact_run(tmp_path_factory) -> Path:
    return train_lift_tvi(tmp_path_factory.mktemp("tvi_skill"))


def test_cloning_fits_the_demos_commands_with_standardised_inputs(exact_run: Path):
    cfg = ddpg_config(exact_run.parent / "unused", "method=tvi", f"checkpoint={exact_run}")
    base = RobosuiteEnv(**env_kwargs(cfg))
    sig = env_signature(base, cfg)
    base.close()
    init = load_tvi_init(exact_run, sig)
    actor = SkillActor(init.eta, init.pi, init.joint_map, range(sig.robot_state_dim, sig.context_dim),
                       hidden_size=16, num_layers=1)
    losses = clone_skill_policy(actor, init.q, init.dataset, updates=150, batch_size=2, lr=3e-3, targets=None,
                                code_noise=0.1)
    assert len(losses) == 150 and sum(losses[-10:]) / 10 < 0.5 * sum(losses[:10]) / 10
    batch = next(iter(TrajectoryBatcher(init.dataset, "train", 100, None, shuffle=False)))
    inputs = demo_option_inputs(batch, init.q, init.pi, actor.option_inputs.object_dims,
                                actor.high_level)[batch.get(("collector", "mask"))]  # η's codes: the default
    standardised = actor.low_level.module[1].module(inputs)  # π's standardisation of what it reads besides s_t
    torch.testing.assert_close(standardised.mean(0), torch.zeros(inputs.shape[-1]), atol=1e-4, rtol=0)
    varied = inputs.std(0) > 1e-5
    torch.testing.assert_close(standardised.std(0)[varied], torch.ones(int(varied.sum())), atol=1e-3, rtol=0)


def test_hier_ddpg_clones_and_fine_tunes_the_skill_policy_on_demos_in_the_checkpoint_units(exact_run: Path,
                                                                                           tmp_path: Path):
    demos = exact_run.parent / "lift.hdf5"
    cfg = ddpg_config(tmp_path / "unused", "method=tvi", f"checkpoint={exact_run}", f"data.path={demos}")
    base = RobosuiteEnv(**env_kwargs(cfg))
    sig = env_signature(base, cfg)
    base.close()
    init = load_tvi_init(exact_run, sig)
    dataset = demo_dataset(cfg, init.dataset)  # the same file, stored again in the checkpoint's units
    assert dataset.dataset_id.endswith(f"-in-{init.dataset.dataset_id}")
    joint_map = check_dataset(dataset, sig, "demos")
    torch.testing.assert_close(joint_map.obs_loc, init.joint_map.obs_loc)
    torch.testing.assert_close(joint_map.obs_scale, init.joint_map.obs_scale)

    run_dir = tmp_path / "skill"
    run(ddpg_config(run_dir, "method=tvi", f"checkpoint={exact_run}", "bc.updates=30", "tvi_actor.skill_size=[12,1]"))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["info"]["tvi_actor"]["low_level"] == "auto"  # the default: the skill policy for tvi on Lift
    state = torch.load(run_dir / "state.pt", weights_only=True)["loss"]
    widths = {tuple(v.shape) for k, v in state.items() if k.endswith("lstm.weight_hh_l0")}
    assert (4 * 12, 12) in widths  # π's LSTM at the size asked for, beside η's
    eta_head = "actor_network_params.actor.module.0.module.2.module.linear.weight"
    initial = torch.load(exact_run / "checkpoint.pt", weights_only=True)["modules"]["eta"]["module.2.module.linear.weight"]
    assert not torch.equal(state[eta_head], initial)  # DDPG moved η's head (π reads its codes) ...
    frozen_dir = tmp_path / "frozen"
    run(ddpg_config(frozen_dir, "method=tvi", f"checkpoint={exact_run}", "tvi_actor.low_level=skill", "bc.updates=30",
                    "optim.freeze_high_level=true"))
    frozen_state = torch.load(frozen_dir / "state.pt", weights_only=True)
    assert torch.equal(frozen_state["loss"][eta_head], initial)  # ... unless it is frozen: then Adam steps π alone
    actor_keys = [k for k in state if k.startswith("actor_network_params.")]
    of_eta = sum(k.startswith("actor_network_params.actor.module.0.") for k in actor_keys)
    stepped = lambda saved: len(saved["actor_optim"]["param_groups"][0]["params"])  # noqa: E731
    assert stepped(torch.load(run_dir / "state.pt", weights_only=True)) == len(actor_keys)
    assert stepped(frozen_state) == len(actor_keys) - of_eta and 0 < of_eta < len(actor_keys)
    first, last = metrics["info"]["bc_loss"]
    assert last < first
    assert [h["frames"] for h in metrics["history"]] == [0, 40, 80] and metrics["history"][-1]["train/updates"] == 20
    assert 0.0 <= metrics["final"]["eval/success_rate"] <= 1.0
    with pytest.raises(ValueError, match="needs method=tvi and a task with objects"):
        run(ddpg_config(tmp_path / "hrl", "method=hrl", f"checkpoint={exact_run}", "tvi_actor.low_level=skill"))
    assert not (tmp_path / "hrl" / "metrics.json").exists()
    # auto (the default) gives hrl, with no q options to clone on, the planned hierarchy instead of refusing
    hrl = make_models(ddpg_config(tmp_path / "hrl", "method=hrl", f"checkpoint={exact_run}"), sig, torch.device("cpu"))
    assert isinstance(hrl.actor.actor, SegmentalActor)
    # an exact checkpoint has no recurrent π to size the cloned policies: flat_il's LSTM takes model.*, as π does
    flat = make_models(ddpg_config(tmp_path / "flat", "method=flat_il", f"checkpoint={exact_run}", "bc.updates=1",
                                   "model.hidden_size=10"), sig, torch.device("cpu"))
    assert {tuple(v.shape) for k, v in flat.actor.state_dict().items() if k.endswith("weight_hh_l0")} == {(40, 10)}
    assert flat.info["policy_size"] == [10, 1]  # recorded in metrics.json's info
