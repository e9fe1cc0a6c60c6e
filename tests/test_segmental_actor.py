"""The exact estimator's hierarchy as an env actor (tvirl.rl.SegmentalActor): option bookkeeping,
the closed-loop command, the recurrent-mode replay DDPG uses, checkpoint checks and the
hier_ddpg recipe with a tiny exact checkpoint on Lift."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import set_recurrent_mode

from tvirl.envs import RobosuiteEnv
from tvirl.modules import TVIModelConfig, make_tvi_modules
from tvirl.modules.options import OptionLengths
from tvirl.rl import PLAN, PI_DELTA, IncompatibleCheckpointError, JointSpaceMap, SegmentalActor, load_tvi_init
from tvirl.rl.option_goals import OptionGoals
from tvirl.rl.segmental_actor import TRACKING_ERROR, GripperLatch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from hier_ddpg import run  # noqa: E402
from hier_ddpg_utils import check_config, env_kwargs, env_signature  # noqa: E402
from lift_runs import ddpg_config, train_lift_tvi  # noqa: E402

STATE, CONTEXT, LENGTHS = 8, 5, (3, 6)


def tiny_actor(**kw) -> SegmentalActor:
    torch.manual_seed(0)
    config = TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=4,
                            option_lengths=OptionLengths(*LENGTHS), context_dim=CONTEXT)
    _, pi, eta = make_tvi_modules(config)
    joint_map = JointSpaceMap.identity(state_dim=STATE, control_freq=20, max_joint_velocity=1.0)
    return SegmentalActor(eta, pi, joint_map, **kw)


def first_step(actor: SegmentalActor, batch: int = 3) -> TensorDict:
    td = TensorDict({"observation": torch.randn(batch, STATE), "prev_action": torch.zeros(batch, STATE),
                     "context": torch.randn(batch, CONTEXT)}, [batch])
    for key, spec in actor.make_tensordict_primer().primers.items(True, True):
        td.set(key, spec.expand(batch, *spec.shape).zero())
    return td


def play(actor: SegmentalActor, steps: int, follow, batch: int = 3) -> list[TensorDict]:
    """``steps`` actor steps; the next state is ``follow(td)`` (a stand-in for the env)."""
    td, out = first_step(actor, batch), []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(steps):
            td = actor(td)
            out.append(td.clone())
            s_next = follow(td)
            td.set(("next", "observation"), s_next)
            td.set(("next", "prev_action"), s_next - td.get("observation"))
            td.set(("next", "context"), td.get("context"))
            td = step_mdp(td, keep_other=True)
    return out


def plan_step(td: TensorDict, offset: int) -> torch.Tensor:
    """The plan's state at the current phase + ``offset`` for every row."""
    start = td.get(("option", "b"))
    k = torch.where(start, torch.zeros_like(td.get(("option", "steps"))), td.get(("option", "steps")))
    plan = td.get(("next", *PLAN))
    return plan[torch.arange(plan.shape[0]), k + offset]


def test_options_last_their_length_pi_plans_only_at_starts_and_z_and_plan_are_held():
    actor = tiny_actor()
    drawn = []
    actor.tracker.decoder.register_forward_hook(lambda module, args, out: drawn.append(args[0].shape[0]))
    steps = play(actor, 40, lambda td: td.get("observation") + td.get(PI_DELTA))
    starts = torch.stack([td.get(("option", "b")) for td in steps], 1)  # [B, T]
    assert starts[:, 0].all()  # a fresh primer starts an option
    assert sum(drawn) == int(starts.sum())  # π ran once per option start, on those rows only
    for row in starts:
        idx = torch.nonzero(row).squeeze(-1).tolist() + [row.numel()]
        lengths = [b - a for a, b in zip(idx[:-1], idx[1:])]
        assert all(LENGTHS[0] <= n <= LENGTHS[1] for n in lengths[:-1]), lengths  # the last one is cut off
    for t in range(1, len(steps)):
        held = ~steps[t].get(("option", "b"))
        assert torch.equal(steps[t].get(("option", "z"))[held], steps[t - 1].get(("option", "z"))[held])
        assert torch.equal(steps[t].get(("next", *PLAN))[held], steps[t - 1].get(("next", *PLAN))[held])
        # the counter the option state carries is the phase the plan is read at
        assert torch.equal(steps[t].get(("option", "steps"))[held], steps[t - 1].get(("next", "option", "steps"))[held])
    # following the plan exactly: no tracking error, and the command is the plan's increment
    for td in steps:
        assert td.get(TRACKING_ERROR).abs().max() < 1e-5
        assert torch.allclose(td.get(PI_DELTA), plan_step(td, 1) - plan_step(td, 0), atol=1e-5)


def test_closed_loop_command_goes_to_zero_on_the_plan_and_pulls_back_to_it():
    actor = tiny_actor(arm_gain=1.0, gripper_gain=1.0)
    steps = play(actor, 12, lambda td: td.get("observation") + td.get(PI_DELTA) + 0.1)
    for td in steps:  # put the observed state at the plan's next state, mid-option: nothing left to command
        td = td.clone()
        td.set("observation", plan_step(td, 1))
        td.set(PLAN, td.get(("next", *PLAN)))
        td.set(("option", "steps"), torch.where(td.get(("option", "b")), 0, td.get(("option", "steps"))))
        td.set(("option", "b"), torch.zeros_like(td.get(("option", "b"))))
        command = actor.tracker(td).get(PI_DELTA)
        assert command.abs().max() < 1e-6
    # an offset state: δ = increment + κ (p_k − s), per dimension (arm κ 0.5, gripper κ 0 = open loop)
    half = tiny_actor(arm_gain=0.5, gripper_gain=0.0)
    offset = torch.linspace(-0.3, 0.3, STATE)
    for td in play(half, 10, lambda td: td.get("observation") + td.get(PI_DELTA) + offset)[1:]:
        error = plan_step(td, 0) - td.get("observation")
        gain = torch.tensor([0.5] * 7 + [0.0])
        assert torch.allclose(td.get(PI_DELTA), plan_step(td, 1) - plan_step(td, 0) + gain * error, atol=1e-5)
        assert torch.allclose(td.get(TRACKING_ERROR), error, atol=1e-6)
    # open loop (κ = 0) ignores the observed state within an option
    open_loop = tiny_actor(arm_gain=0.0, gripper_gain=0.0)
    for td in play(open_loop, 10, lambda td: td.get("observation") + 0.2)[1:]:
        assert torch.allclose(td.get(PI_DELTA), plan_step(td, 1) - plan_step(td, 0), atol=1e-6)


def test_forced_replan_starts_an_option_every_k_steps_with_etas_code_for_the_observed_state():
    actor = tiny_actor(replan_every=2)
    steps = play(actor, 12, lambda td: td.get("observation") + td.get(PI_DELTA))
    starts = torch.stack([td.get(("option", "b")) for td in steps], 1)
    assert starts[:, ::2].all()  # min length 3 > 2: every start after the first is a forced one
    for td in steps:
        forced = td.get(("option", "b"))
        assert torch.equal(td.get(("option", "z"))[forced], td.get(("eta", "z_loc"))[forced])


def test_planned_termination_ends_each_option_at_the_length_its_code_plans():
    actor = tiny_actor(planned_termination=True)
    g = torch.Generator().manual_seed(0)

    def random_length_fraction(module, args, td):  # an untrained η plans ~one length: give it a spread
        loc = td.get(("eta", "z_loc")).clone()
        loc[..., -1] = torch.rand(loc.shape[:-1], generator=g)
        td.set(("eta", "z_loc"), loc)

    actor.high_level.register_forward_hook(random_length_fraction)
    steps = play(actor, 40, lambda td: td.get("observation") + td.get(PI_DELTA))
    starts = torch.stack([td.get(("option", "b")) for td in steps], 1)
    codes = torch.stack([td.get(("option", "z")) for td in steps], 1)
    planned = actor.tracker.decoder.planned_length(codes)  # [B, T]
    lengths_seen = set()
    for row in range(starts.shape[0]):
        idx = torch.nonzero(starts[row]).squeeze(-1).tolist()
        for a, b in zip(idx[:-1], idx[1:]):
            assert b - a == int(planned[row, a]), (row, a, b, planned[row, a])  # the option lasted its plan
            lengths_seen.add(b - a)
    assert len(lengths_seen) > 1  # the codes plan different lengths, and each is kept
    for td in steps:  # a new option takes eta's mean code; a held one keeps its code
        new = td.get(("option", "b"))
        assert torch.equal(td.get(("option", "z"))[new], td.get(("eta", "z_loc"))[new])
    amortised = TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=4, segment_model="amortised",
                               option_lengths=OptionLengths(*LENGTHS), context_dim=CONTEXT)
    _, pi, eta = make_tvi_modules(amortised)
    joint_map = JointSpaceMap.identity(state_dim=STATE, control_freq=20, max_joint_velocity=1.0)
    with pytest.raises(ValueError, match="hold no option length"):
        SegmentalActor(eta, pi, joint_map, planned_termination=True)


def test_gripper_latch_follows_the_plans_direction_and_holds_it():
    joint_map = JointSpaceMap.identity(state_dim=STATE, control_freq=20, max_joint_velocity=1.0)
    latch = GripperLatch(joint_map, threshold=0.05, lookahead=2, settle=3)
    grip = torch.tensor([0.0, 0.0, 0.2, 0.4, 0.4, 0.4, 0.4, 0.1, -0.2, -0.2])  # close, hold (blocked), open
    plan = torch.zeros(1, grip.numel(), STATE)
    plan[0, :, -1] = grip
    latched, out = torch.zeros(1, 1), []
    for k in range(grip.numel() - 1):
        latched = latch(plan, torch.tensor([k]), latched, torch.tensor([k + 3]))
        out.append(float(latched))
    assert out == [1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0]
    # before the settle steps the latch stays open, whatever the plan
    assert float(latch(plan, torch.tensor([1]), torch.zeros(1, 1), torch.tensor([2]))) == -1.0
    # in the actor: the gripper's state difference commands exactly +-1 (soft-clipped)
    actor = tiny_actor(gripper_latch=0.05)
    for td in play(actor, 8, lambda td: td.get("observation") + td.get(PI_DELTA)):
        assert torch.allclose(td.get(PI_DELTA)[:, -1].abs() * joint_map.gain[-1], torch.ones(3))


def linear_goals() -> OptionGoals:
    """Option goals of random-walk demos whose context is a linear map of the state."""
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(12, 20, STATE, generator=g).cumsum(1) * 0.1
    ctx = obs @ torch.randn(STATE, CONTEXT, generator=g)
    starts = torch.rand(12, 20, generator=g) < 0.2
    starts[:, 0] = True
    return OptionGoals.fit(obs, ctx, starts, torch.ones(12, 20), neighbours=4)


@pytest.mark.parametrize("goals", [False, True])
def test_recurrent_mode_replays_the_step_by_step_rollout_from_its_stored_state_with_gradients(goals: bool):
    actor = tiny_actor(arm_gain=0.7, gripper_latch=0.05, replan_every=4, goals=linear_goals() if goals else None)
    follow = lambda td: td.get("observation") + 0.9 * td.get(PI_DELTA)  # noqa: E731
    steps = play(actor, 14, follow, batch=2)
    record = torch.stack(steps, 1)[:, 5:13]  # a slice that starts inside an option
    if goals:  # the goals move the commands away from the bare plan's
        bare = torch.stack(play(tiny_actor(arm_gain=0.7, gripper_latch=0.05, replan_every=4), 14, follow, batch=2), 1)
        assert (bare.get(PI_DELTA)[:, 1:, :7] - torch.stack(steps, 1).get(PI_DELTA)[:, 1:, :7]).abs().amax() > 1e-3
    inputs = record.select("observation", "prev_action", "context", "is_init", strict=False).clone()
    inputs.update(record.select(("option", "prev_z"), ("option", "prev_b"), ("option", "steps"), PLAN,
                                ("option", "gripper"), ("option", "episode_steps"), "recurrent_state"))
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(inputs)
    assert torch.allclose(out.get(PI_DELTA), record.get(PI_DELTA), atol=1e-5)
    assert torch.equal(out.get(("option", "b")), record.get(("option", "b")))
    out.get("action").pow(2).sum().backward()
    decoder_grad = sum(p.grad.abs().sum() for p in actor.tracker.decoder.parameters() if p.grad is not None)
    z_head = actor.high_level.module[-3]  # η's head (b logits, z loc, z scale)
    assert decoder_grad > 0 and any(p.grad is not None and p.grad.abs().sum() > 0 for p in z_head.parameters())


def test_code_size_mismatch_is_refused():
    config = TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=4, option_lengths=OptionLengths(3, 6),
                            segment_model="amortised")
    _, pi, _ = make_tvi_modules(config)
    _, _, eta = make_tvi_modules(TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=5,
                                                option_lengths=OptionLengths(3, 6), segment_model="amortised"))
    joint_map = JointSpaceMap.identity(state_dim=STATE, control_freq=20, max_joint_velocity=1.0)
    with pytest.raises(ValueError, match="η's codes have 5 dims, π's option model reads 4"):
        SegmentalActor(eta, pi, joint_map)


# ------------------------------------------------------------------ a tiny exact checkpoint on Lift
@pytest.fixture(scope="module")
def exact_run(tmp_path_factory) -> Path:
    """An exact-estimator TVI run (the recipe's default estimator; tiny sizes, a few updates) on 3 Lift demos."""
    return train_lift_tvi(tmp_path_factory.mktemp("tvi_exact"))


def test_exact_checkpoint_loads_and_mismatches_are_refused_before_anything_runs(exact_run: Path, tmp_path: Path):
    cfg = ddpg_config(tmp_path / "unused", "method=tvi", f"checkpoint={exact_run}")
    base = RobosuiteEnv(**env_kwargs(cfg))
    init = load_tvi_init(exact_run, env_signature(base, cfg))
    assert init.exact and init.model.option_lengths == OptionLengths(3, 6)
    base.close()
    for overrides, error, match in (
        (["env.task=PickPlaceCan"], IncompatibleCheckpointError, "context_dim is 60, the PickPlaceCan env gives 64"),
        (["env.control_freq=10"], IncompatibleCheckpointError, "control_freq=10"),
        (["method=hrl_init"], ValueError, "hrl_init behaviour-clones a recurrent π"),
    ):
        run_dir = tmp_path / overrides[0].replace("=", "_")
        with pytest.raises(error, match=match):
            c = ddpg_config(run_dir, "method=tvi", f"checkpoint={exact_run}", *overrides)
            check_config(c)
            run(c)
        assert not (run_dir / "metrics.json").exists()


def test_hier_ddpg_evaluates_and_fine_tunes_the_exact_hierarchy(exact_run: Path, tmp_path: Path):
    run_dir = tmp_path / "tvi_exact"
    run(ddpg_config(run_dir, "method=tvi", f"checkpoint={exact_run}", "tvi_actor.low_level=plan"))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["info"]["tvi_actor"]["arm_gain"] == 1.0
    assert [h["frames"] for h in metrics["history"]] == [0, 40, 80]
    assert metrics["history"][-1]["train/updates"] == 20
    assert all(torch.isfinite(torch.tensor(h["train/loss_actor"])) for h in metrics["history"][1:])
    assert 0.0 <= metrics["final"]["eval/success_rate"] <= 1.0
    # DDPG moved the actor's parameters: π's decoder and η's head (z at option starts) differ from the checkpoint's
    state = torch.load(run_dir / "state.pt", weights_only=True)["loss"]
    init = torch.load(exact_run / "checkpoint.pt", weights_only=True)["modules"]
    tuned = "actor_network_params.actor.module."
    # the tracker's place in the sequence: after η (and the planned termination the primitives get)
    tracker = tuned + next(f"{i}." for i in range(1, 4) if f"{tuned}{i}.decoder.log_scale" in state)
    decoder = {k: v for k, v in init["q"].items() if k.startswith("decoder.") and tracker + k in state}
    assert decoder and any(not torch.equal(state[tracker + k], v) for k, v in decoder.items())
    assert not torch.equal(state[tuned + "0.module.2.module.linear.weight"], init["eta"]["module.2.module.linear.weight"])
    assert metrics["info"]["tvi_actor"]["goals"] == "auto" and tracker + "goals.goal" in state  # on for method=tvi


def test_folding_the_standardisation_into_eta_gives_the_same_outputs_on_raw_inputs():
    from tvirl.modules.hierarchical import PreviousStepInputs
    from tvirl.rl.high_level_refit import fold_standardisation

    config = TVIModelConfig(STATE, STATE, action_rms=0.1, hidden_size=8, z_dim=4, option_lengths=OptionLengths(3, 6),
                            context_dim=CONTEXT, segment_model="amortised")
    _, _, eta = make_tvi_modules(config)
    T = 9
    td = TensorDict({"observation": torch.randn(2, T, STATE) * 3 + 1, "action": torch.randn(2, T, STATE) * 0.1,
                     "context": torch.randn(2, T, CONTEXT) * 0.02 + 0.5, ("option", "b"): torch.rand(2, T) < 0.3,
                     ("option", "z"): torch.randn(2, T, 4)}, [2, T])
    td = PreviousStepInputs(prev_action_key="prev_action")(td)
    inputs = {"observation": (torch.full((STATE,), 1.0), torch.full((STATE,), 3.0)),
              "prev_action": (torch.zeros(STATE), torch.full((STATE,), 0.1)),
              "context": (torch.full((CONTEXT,), 0.5), torch.full((CONTEXT,), 0.02))}
    scaled = td.clone()
    for key, (mean, std) in inputs.items():
        scaled.set(key, (td.get(key) - mean) / std)
    with torch.no_grad(), set_recurrent_mode(True):
        want = eta(scaled.clone()).get(("eta", "z_loc"))
        fold_standardisation(eta, inputs, eta(scaled.clone()))
        got = eta(td.clone()).get(("eta", "z_loc"))
    assert torch.allclose(got, want, atol=1e-4)
