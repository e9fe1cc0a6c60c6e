"""Before-RL success of the exact TVI hierarchy (η → π) on the robot, per closed-loop variant.

    python benchmarks/tvi_actor.py --checkpoint <TVI run> --task Lift --variants open track \\
        --episodes 50 --eval-seeds 10000 20000 30000 --max-steps 200 --plot lift.png

Loads an exact-estimator checkpoint the way ``recipes/hier_ddpg.py method=tvi`` does
(:func:`tvirl.rl.load_tvi_init`, the recipe's env in the dataset's units) and runs
:class:`tvirl.rl.SegmentalActor` deterministically (greedy b, mean z) in the env, one variant
of π's closed loop at a time (a name of :data:`VARIANTS`, or ``key=value,...`` of its keywords). Per variant and block of ``--episodes`` seeded episodes (episode i of a block
from ``eval_seed + i``; an episode ends at success or ``--max-steps``) it prints the success
rate, the phase each episode reached (reach / grasp / lift / success, read from the simulator as
``benchmarks/bc_diagnosis.py`` does), the gripper's first close relative to the first step the
grip site is within 2 cm of the object, how close the episodes that never reach it come (cm,
quartiles), the options' median length, and the arm's tracking
error |p_k − s_t| (rad) against the plan; then mean ± std of the success rate over the blocks.
``--plot``: one episode's planned and observed joint paths per variant, and its grip site's
distance to the object.

``--oracle-demos N`` separates π from η: the first N held-out demos are replayed from their own
seeds with q's MAP options of that demo (its option starts and codes, computed offline from the
recorded trajectory) instead of η's choices, through the same closed loop (``--oracle-variant``);
it also prints η's teacher-forced code error at the MAP option starts, relative to the codes' spread.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import set_recurrent_mode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bc_diagnosis import PHASES, REACH_M, Probe, first, first_close, phase_reached, recipe_config  # noqa: E402
from hier_ddpg_utils import env_kwargs, env_signature, make_env  # noqa: E402

import h5py  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from tvirl.data.readers.hdf5io import demo_names  # noqa: E402
from tvirl.data.sampler import TrajectoryBatcher  # noqa: E402
from tvirl.modules.hierarchical import PreviousStepInputs  # noqa: E402

from tvirl.envs import RobosuiteEnv  # noqa: E402
from tvirl.rl import PLAN, OptionGoals, SegmentalActor, load_tvi_init  # noqa: E402
from tvirl.rl.high_level_refit import refit_high_level  # noqa: E402
from tvirl.rl.normalization import ARM_DOF  # noqa: E402
from tvirl.rl.segmental_actor import TRACKING_ERROR  # noqa: E402

VARIANTS = {  # name: SegmentalActor keywords
    "open": {"arm_gain": 0.0},                           # open-loop playback of the option's increments
    "track": {"arm_gain": 1.0},                          # arm commanded to the plan's next state
    "track_half": {"arm_gain": 0.5},
    "track_all": {"arm_gain": 1.0, "gripper_gain": 1.0},  # the gripper tracked too
    "reanchor": {"arm_gain": 0.0, "reanchor": True},     # the option's increment re-drawn from the observed state
    "latch": {"arm_gain": 1.0, "gripper_latch": 0.05},   # track + the gripper latched on the plan's direction
    "replan5": {"arm_gain": 1.0, "gripper_latch": 0.05, "replan_every": 5},  # + a new option every 5 steps
    "planned": {"arm_gain": 1.0, "gripper_latch": 0.05, "planned_termination": True},  # latch + options end at
    "goals": {"arm_gain": 1.0, "gripper_latch": 0.05, "planned_termination": True,      # their planned length;
              "goals": True},                                   # + each option's end moved to its goal in the context
}
KEYS = {"arm_gain": float, "gripper_gain": float, "reanchor": lambda v: v in ("1", "true"), "replan_every": int,
        "gripper_latch": float, "planned_termination": lambda v: v in ("1", "true"), "goals": lambda v: v in ("1", "true")}


def parse_variant(name: str) -> dict:
    """A name of :data:`VARIANTS`, or ``key=value,...`` of SegmentalActor's keywords."""
    if name in VARIANTS:
        return VARIANTS[name]
    try:
        pairs = dict(item.split("=") for item in name.split(","))
        return {key: KEYS[key](value) for key, value in pairs.items()}
    except (KeyError, ValueError):
        raise SystemExit(f"unknown variant {name!r}: one of {sorted(VARIANTS)} or key=value,... with keys {sorted(KEYS)}")


class ProbeRecord:
    """One episode's phase probes, step by step: distance to the object, grasp, height, success."""

    def __init__(self, env) -> None:
        self.probe = Probe(env)
        self.values: dict[str, list] = {"dist": [], "grasp": [], "height": [], "success": []}

    def after_step(self) -> bool:
        """Record the probes of the state just reached; True on success."""
        for values, value in zip(self.values.values(), self.probe()):
            values.append(value)
        return bool(self.values["success"][-1])

    def arrays(self) -> dict[str, np.ndarray]:
        return {key: np.array(values) for key, values in self.values.items()}


def episode(env, actor, seed: int, max_steps: int, scale: torch.Tensor) -> dict:
    """One deterministic episode from ``seed``, ending at success; per-step probes and plan."""
    env.set_seed(seed)
    td = env.reset()
    record = ProbeRecord(env)
    grip, starts, errors, observed, planned = [], [], [], [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            td = actor(td)
            starts.append(bool(td.get(("option", "b"))))
            errors.append(float((td.get(TRACKING_ERROR)[:ARM_DOF] * scale[:ARM_DOF]).abs().max()))
            observed.append(td.get("observation").clone())
            k = int(0 if starts[-1] else td.get(("option", "steps")))
            planned.append(td.get(("next", *PLAN))[k].clone())
            grip.append(float(td.get("action")[-1]))
            td = env.step(td)
            if record.after_step():
                break
            td = step_mdp(td)
    return {**record.arrays(), "grip": np.array(grip), "starts": np.array(starts), "errors": np.array(errors),
            "observed": torch.stack(observed), "planned": torch.stack(planned)}


def map_options(init, posterior, count: int) -> tuple[list[int], TensorDictBase]:
    """The first ``count`` held-out demos (file index, batch) with q's MAP options written in."""
    ids = init.dataset.split_ids("test")[:count]
    batch = next(iter(TrajectoryBatcher(init.dataset, "test", 10_000, None, shuffle=False)))[: len(ids)]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        posterior(batch)
    return ids, batch


def eta_code_error(eta, batch) -> dict:
    """η teacher-forced on the demos' MAP options: its code at the MAP starts against q's, in units of
    q's code spread (1: no better than the mean code), and how often its b agrees with the MAP starts."""
    td = batch.clone()
    PreviousStepInputs(option_b_key=eta.option_b_key, option_z_key=eta.option_z_key)(td)
    mask, b, z = td.get(("collector", "mask")), td.get(eta.option_b_key).bool(), td.get(eta.option_z_key)
    with torch.no_grad(), set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = eta(td.exclude(eta.option_b_key, eta.option_z_key))
    starts = mask & b
    err = (out.get(eta.z_loc_key)[starts] - z[starts]).pow(2).sum(-1).mean()
    spread = (z[starts] - z[starts].mean(0)).pow(2).sum(-1).mean()
    free = mask & (td.get(eta.option_steps_key) >= eta.option_lengths.min)
    agree = (out.get(eta.option_b_key).bool() == b)[free].float().mean()
    return {"eta_code_error_over_spread": round(float(err / spread), 3), "eta_b_agreement_free_steps": round(float(agree), 3)}


def oracle_episode(env, actor: SegmentalActor, joint_map, seed: int, b: torch.Tensor, z: torch.Tensor,
                   extra: int) -> dict:
    """A demo's seed, its MAP options (``b``, ``z``) played through the actor's π and closed loop
    instead of η's (``extra`` steps past the demo's end hold the last plan's end state)."""
    tracker, eta = actor.tracker, actor.high_level
    env.set_seed(seed)
    td = env.reset()  # the primer's zeros: plan, counter (and gripper latch)
    record = ProbeRecord(env)
    grip, errors = [], []
    steps = torch.zeros((), dtype=torch.long)
    with torch.no_grad():
        for t in range(b.shape[0] + extra):
            start = torch.tensor(bool(b[t]) if t < b.shape[0] else False)
            td.set(eta.option_b_key, start).set(eta.option_z_key, z[min(t, b.shape[0] - 1)])
            td.set(eta.option_steps_key, steps)
            td = tracker(td)
            steps = torch.ones_like(steps) if start else steps + 1
            errors.append(float((td.get(TRACKING_ERROR)[:ARM_DOF] * joint_map.obs_scale[:ARM_DOF]).abs().max()))
            td.set("action", joint_map.delta_to_command(td.get(tracker.delta_key)))
            grip.append(float(td.get("action")[-1]))
            td = env.step(td)
            if record.after_step():
                break
            td = step_mdp(td)
    return {**record.arrays(), "grip": np.array(grip), "errors": np.array(errors)}


def option_lengths(starts: np.ndarray) -> list[int]:
    idx = np.flatnonzero(starts)
    return np.diff(np.append(idx, len(starts))).tolist()


def block(env, actor, seed: int, episodes: int, max_steps: int, scale: torch.Tensor) -> tuple[dict, dict]:
    phases, lags, steps, lengths, errors, misses, shown = [], [], [], [], [], [], None
    for i in range(episodes):
        ep = episode(env, actor, seed + i, max_steps, scale)
        shown = shown or ep
        phases.append(phase_reached(ep))
        if phases[-1] == "none":
            misses.append(100 * float(ep["dist"].min()))
        reach, close = first(ep["dist"] < REACH_M), first_close(ep["grip"])
        if reach is not None and close is not None:
            lags.append(close - reach)
        if ep["success"].any():
            steps.append(len(ep["success"]))
        lengths += option_lengths(ep["starts"])
        errors.append(float(np.median(ep["errors"])))
    return {"episodes": episodes, "success_rate": phases.count("success") / episodes,
            "phases": {p: phases.count(p) for p in PHASES},
            "median_first_close_minus_first_reach": float(np.median(lags)) if lags else None,
            "closed_before_reaching": sum(lag < 0 for lag in lags),
            "never_reached_closest_cm_quartiles": np.percentile(misses, [25, 50, 75]).round(1).tolist() if misses else None,
            "median_steps_to_success": float(np.median(steps)) if steps else None,
            "median_option_length": float(np.median(lengths)),
            "median_arm_tracking_error_rad": round(float(np.median(errors)), 4)}, shown


def plot(shown: dict[str, dict], loc: torch.Tensor, scale: torch.Tensor, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dims = list(range(ARM_DOF)) + [ARM_DOF]
    fig, axes = plt.subplots(len(shown) + 1, 1, figsize=(9, 2.6 * (len(shown) + 1)), squeeze=False)
    for ax, (name, ep) in zip(axes[:-1, 0], shown.items()):
        obs, plan = ep["observed"] * scale + loc, ep["planned"] * scale + loc
        for j, color in zip(dims, plt.cm.tab10.colors):
            ax.plot(obs[:, j], color=color, lw=1.2)
            ax.plot(plan[:, j], color=color, lw=0.8, ls="--")
        for t in np.flatnonzero(ep["starts"]):
            ax.axvline(t, color="0.85", lw=0.6, zorder=0)
        ax.set_title(f"{name}: {phase_reached(ep)} (solid observed, dashed plan; grey: option starts)", fontsize=9)
        ax.set_ylabel("joint (rad) / gripper")
    for name, ep in shown.items():
        axes[-1, 0].plot(100 * ep["dist"], lw=1.2, label=name)
    axes[-1, 0].axhline(100 * REACH_M, color="0.5", lw=0.8, ls=":")
    axes[-1, 0].set_ylabel("grip site to object (cm)")
    axes[-1, 0].set_yscale("log")
    axes[-1, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def oracle(init, base, cfg, args, goals: OptionGoals | None) -> None:
    """π alone: held-out demos from their seeds with q's MAP options (see the module doc)."""
    from tvirl.checkpoint import load_tvi

    posterior = load_tvi(init.path).q
    ids, batch = map_options(init, posterior, args.oracle_demos)
    path = init.dataset.metadata["request"]["path"]
    with h5py.File(path, "r") as f:
        seeds = [int(f["data"][name].attrs["seed"]) for name in demo_names(f, path)]
    actor = make_actor(init, args.oracle_variant, goals)
    env = make_env(env_kwargs(cfg), init.joint_map, actor.make_tensordict_primer(), base=base)
    mask = batch.get(("collector", "mask"))
    phases, errors, lengths = [], [], []
    for i, episode_id in enumerate(ids):
        n = int(mask[i].sum())
        b, z = batch.get(init.eta.option_b_key)[i, :n], batch.get(init.eta.option_z_key)[i, :n]
        ep = oracle_episode(env, actor, init.joint_map, seeds[episode_id], b, z, 20)
        phases.append(phase_reached(ep))
        errors.append(float(np.median(ep["errors"])))
        lengths += option_lengths(b.numpy())
    print(json.dumps({"task": args.task, "oracle": "q's MAP options of held-out demos, from their seeds",
                      "variant": args.oracle_variant, "episodes": len(ids),
                      "success_rate": phases.count("success") / len(ids), "phases": {p: phases.count(p) for p in PHASES},
                      "median_map_option_length": float(np.median(lengths)),
                      "median_arm_tracking_error_rad": round(float(np.median(errors)), 4),
                      **eta_code_error(init.eta, batch)}), flush=True)


def goals_for(init, variants: list[str]) -> OptionGoals | None:
    """The option goals of q's MAP options of the train demos, if a variant asks for them (printed summary)."""
    if not any(parse_variant(name).get("goals") for name in variants):
        return None
    goals = OptionGoals.from_demonstrations(init.q, init.dataset)
    influence = goals.weight * goals.sensitivity.pow(2).sum(-2)  # per option and context entry: w_c |G_c|²
    print(json.dumps({"option_goals": {"options": len(influence), "neighbours_of_each": "a tenth of the train demos",
                                       "most_weighted_context_dims": influence.median(0).values.topk(6).indices.tolist(),
                                       "modelled_context_dims_median": float((goals.weight > 0).sum(-1).float().median())}}),
          flush=True)
    return goals


def make_actor(init, variant: str, goals: OptionGoals | None) -> SegmentalActor:
    keywords = parse_variant(variant)
    return SegmentalActor(init.eta, init.pi, init.joint_map,
                          **{**keywords, "goals": goals if keywords.get("goals") else None})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="exact-estimator TVI run dir or checkpoint.pt")
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--variants", nargs="*", default=["open", "track"])
    parser.add_argument("--episodes", type=int, default=50, help="episodes per block")
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[10_000], help="first seed of each block")
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--oracle-demos", type=int, default=0, help="held-out demos replayed with q's MAP options")
    parser.add_argument("--oracle-variant", default="track")
    parser.add_argument("--refit-eta", type=int, default=0,
                        help="re-fit η on q's MAP options with standardised inputs for this many updates first")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = recipe_config(args.task, args.max_steps)
    base = RobosuiteEnv(**env_kwargs(cfg), seed=args.eval_seeds[0])
    init = load_tvi_init(args.checkpoint, env_signature(base, cfg))
    if not init.exact:
        raise SystemExit(f"{args.checkpoint}: model.estimator={init.model.estimator}; this script runs exact checkpoints")
    loc, scale = init.joint_map.obs_loc, init.joint_map.obs_scale
    if args.refit_eta:
        from tvirl.checkpoint import load_tvi

        posterior = load_tvi(init.path).q
        _, batch = map_options(init, posterior, 20)
        before = eta_code_error(init.eta, batch)
        losses = refit_high_level(init.eta, posterior, init.dataset, updates=args.refit_eta)
        print(json.dumps({"refit_eta": {"updates": args.refit_eta, "loss": [round(losses[0], 3), round(losses[-1], 3)],
                                        "held_out_before": before, "held_out_after": eta_code_error(init.eta, batch)}}),
              flush=True)
    goals = goals_for(init, args.variants + ([args.oracle_variant] if args.oracle_demos else []))  # fitted once
    if args.oracle_demos:
        oracle(init, base, cfg, args, goals)
    summary, shown = {}, {}
    for name in args.variants:
        actor = make_actor(init, name, goals)
        env = make_env(env_kwargs(cfg), init.joint_map, actor.make_tensordict_primer(), base=base)
        rates = []
        for seed in args.eval_seeds:
            out, ep = block(env, actor, seed, args.episodes, args.max_steps, scale)
            shown.setdefault(name, ep)
            rates.append(out["success_rate"])
            print(json.dumps({"task": args.task, "variant": name, "eval_seed": seed, **out}), flush=True)
        summary[name] = {"success_rate_per_block": rates, "mean": float(np.mean(rates)), "std": float(np.std(rates))}
    print(json.dumps({"task": args.task, "checkpoint": str(args.checkpoint), "episodes_per_block": args.episodes,
                      "max_steps": args.max_steps, "summary": summary}))
    if args.plot:
        plot(shown, loc, scale, args.plot, f"{args.task}: η → π, {args.checkpoint}")


if __name__ == "__main__":
    main()
