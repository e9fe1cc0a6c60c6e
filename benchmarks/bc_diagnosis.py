"""Why does behaviour cloning (``flat_il`` before RL) fail, and does the fix work?

    python benchmarks/bc_diagnosis.py --demos /tmp/bc/lift100.hdf5 --task Lift --seeds 0 1 2
    python benchmarks/bc_diagnosis.py --demos ... --old     # the recipe's flat_il before the fix

Trains the ``flat_il`` actor (``tvirl.rl.FlatActor``) by behaviour cloning on the train split of
a recorder file (``recipes/collect_demos.py``), in the hier_ddpg recipe's units (its data
config and env), then prints, per seed:

* ``heldout``: the action error on the held-out demos, teacher-forced, as a fraction of the
  action variance per dim (1 − R²), the mean |arm command| error, and the gripper command's
  sign against the demo's (before the demo's grasp starts / from then on);
* ``demo_rollouts``: closed loop from each held-out demo's own seed: the joint error (rad)
  against that demo at 25/50/75/100 % of its length, the first step it exceeds 0.1 rad, the
  phase reached (reach / grasp / lift / success) and the first gripper-closing step against
  the demo's; and the same for the **open-loop replay** of the policy's own teacher-forced
  predictions on the demo (through the actor's command map) — if replay succeeds where the closed
  loop fails, errors compound online (covariate shift), else the predictions themselves are off;
  and the replay of the demo's own state differences through the same command map (``demo_replay``:
  what the interface allows);
* ``eval``: success over ``--episodes`` seeded episodes (seed ``--eval-seed + i``, as the
  recipe's Evaluator), the phases reached and the gripper timing (first close relative to
  the first step the grip site is within 2 cm of the object).

``--old`` (or the single switches ``--raw-units``, ``--sorted-context``, ``--prev-action 1``,
``--context all``, ``--gripper-targets 0``) rebuilds what ``flat_il`` did before: raw inputs and
loss, the env's context in torchrl's sorted key order (object_state first) while the demos
store robot_state first, a_{t-1} and the whole context as inputs, the gripper's state change as
target, 8×128 and 2,000 updates; not the old tanh command map (``DeltaToCommand`` now uses
``soft_clip``). Defaults of the other switches come from the recipe's config.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import set_recurrent_mode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from hier_ddpg_utils import env_kwargs, env_signature, make_env  # noqa: E402

from tvirl.data.readers.hdf5io import demo_names  # noqa: E402
from tvirl.data.sampler import TrajectoryBatcher  # noqa: E402
from tvirl.data.storage import load_dataset  # noqa: E402
from tvirl.envs import RobosuiteEnv  # noqa: E402
from tvirl.rl import FLAT_DELTA, FlatActor, behaviour_clone, check_dataset, prepare_demo_batch  # noqa: E402
from tvirl.rl.bc import ExpertTargets, GripperTargets, demo_statistics, input_noise_scales  # noqa: E402
from tvirl.rl.normalization import ARM_DOF  # noqa: E402

GRIP_SITE = "gripper0_right_grip_site"
PHASES = ("none", "reach", "grasp", "lift", "success")
REACH_M, LIFT_M, DIVERGED_RAD = 0.02, 0.04, 0.1


def recipe_config(task: str, max_steps: int):
    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "hier_ddpg" / "hier_ddpg.yaml")
    # the recipe composes conf/data/robosuite.yaml under `data` through its defaults list
    cfg.data = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "conf" / "data" / "robosuite.yaml"), cfg.data)
    cfg.env.task, cfg.env.max_steps = task, max_steps
    return cfg


def open_demos(cfg, path: Path, root: Path):
    """The recipe's demonstration dataset of ``path`` and the seed of each of its episodes."""
    data = OmegaConf.to_container(cfg.data, resolve=True)
    data.update(path=str(path), name=f"bc_{path.stem}", root=str(root))
    dataset = load_dataset(data)
    with h5py.File(path, "r") as f:
        seeds = [int(f["data"][name].attrs["seed"]) for name in demo_names(f, str(path))]
    return dataset, seeds


class Probe:
    """Per-step task progress read from the simulator: grip-site distance to the object (a nut's
    handle), grasp, object height above its start, success."""

    def __init__(self, env) -> None:
        self.base = env.base_env
        suite = self.base.suite_env
        if hasattr(suite, "cube"):  # Lift
            self.obj = suite.cube
        elif hasattr(suite, "nuts"):  # NutAssembly: the task's nut, reached at its handle
            self.obj = suite.nuts[suite.nut_id]
        else:  # PickPlace
            self.obj = suite.objects[suite.object_id]
        self.body = suite.sim.model.body_name2id(self.obj.root_body)
        handle = getattr(self.obj, "important_sites", {}).get("handle")
        self.target = suite.sim.model.site_name2id(handle) if handle else None
        self.site = suite.sim.model.site_name2id(GRIP_SITE)
        self.suite, self.start_z = suite, None

    def __call__(self) -> tuple[float, bool, float, bool]:
        data = self.suite.sim.data
        pos = data.body_xpos[self.body]
        if self.start_z is None:
            self.start_z = float(pos[2])
        target = pos if self.target is None else data.site_xpos[self.target]
        dist = float(np.linalg.norm(data.site_xpos[self.site] - target))
        grasp = bool(self.suite._check_grasp(gripper=self.suite.robots[0].gripper, object_geoms=self.obj))
        return dist, grasp, float(pos[2]) - self.start_z, self.base.is_success()


def run_episode(env, seed: int, max_steps: int, actor=None, commands: torch.Tensor | None = None) -> dict:
    """One episode from ``seed``, acting with ``actor`` (closed loop) or replaying ``commands``."""
    env.set_seed(seed)
    td = env.reset()
    probe = Probe(env)
    states, acts, dist, grasp, height, success = [env.base_env.joint_state()], [], [], [], [], []
    steps = max_steps if commands is None else min(max_steps, commands.shape[0])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(steps):
            td = actor(td) if commands is None else td.set("action", commands[t])
            td = env.step(td)
            d, g, h, s = probe()
            states.append(env.base_env.joint_state())
            acts.append(td.get("action").numpy().copy())
            dist.append(d), grasp.append(g), height.append(h), success.append(s)
            td = step_mdp(td)
    return {"states": np.stack(states), "actions": np.stack(acts), "dist": np.array(dist),
            "grasp": np.array(grasp), "height": np.array(height), "success": np.array(success)}


def phase_reached(ep: dict) -> str:
    if ep["success"].any():
        return "success"
    if (ep["grasp"] & (ep["height"] > LIFT_M)).any():
        return "lift"
    if ep["grasp"].any():
        return "grasp"
    return "reach" if (ep["dist"] < REACH_M).any() else "none"


def first(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def first_close(gripper_commands: np.ndarray, skip: int = 5, run: int = 3) -> int | None:
    """First step ``t >= skip`` from which the gripper is commanded to close ``run`` steps in a
    row (the first steps are skipped: after a reset robosuite's gripper driver moves the
    fingers towards the middle, so every demo's gripper state difference starts positive)."""
    closing = gripper_commands > 0
    for t in range(skip, len(closing) - run + 1):
        if closing[t : t + run].all():
            return t
    return None


def teacher_forced(actor, batch) -> torch.Tensor:
    """The actor's state differences along demonstrations (recurrent mode from a zero state)."""
    with torch.no_grad(), set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(prepare_demo_batch(batch.clone(), actor)).get(FLAT_DELTA)


def heldout_errors(actor, dataset, joint_map, targets=None) -> dict:
    """Teacher-forced errors on the held-out demos against the BC labels (``targets``: the
    expert's commands, else the realised state differences)."""
    batch = next(iter(TrajectoryBatcher(dataset, "test", 10_000, None, shuffle=False)))
    true = batch.get("action") if targets is None else targets(batch)
    pred, mask = teacher_forced(actor, batch), batch.get(("collector", "mask"))
    skill = batch.get(("skill", "id"))
    var = true[mask].var(0)
    err = ((pred - true)[mask] ** 2).mean(0) / var
    cmd_pred, cmd_true = joint_map.delta_to_command(pred), joint_map.delta_to_command(true)
    grasp_id = 2  # the plans' skill ids: 0 reach, 1 descend, 2 grasp, ...
    before, after = mask & (skill < grasp_id), mask & (skill >= grasp_id)
    return {
        "normalised_mse_per_dim": [round(float(e), 3) for e in err],
        "arm_command_abs_error": float((cmd_pred - cmd_true)[mask][:, :-1].abs().mean()),
        "gripper_closing_before_grasp": float((cmd_pred[..., -1] > 0)[before].float().mean()),
        "gripper_opening_from_grasp": float((cmd_pred[..., -1] < 0)[after].float().mean()),
        "demo_gripper_opening_from_grasp": float((cmd_true[..., -1] < 0)[after].float().mean()),
    }


def demo_rollouts(actor, env, dataset, seeds: list[int], joint_map, count: int, margin: int) -> dict:
    """Closed loop and open-loop replay of the policy's predictions from held-out demos' seeds."""
    ids = dataset.split_ids("test")[:count]
    batcher = TrajectoryBatcher(dataset, "test", 10_000, None, shuffle=False)
    batch = next(iter(batcher))[: len(ids)]
    preds = teacher_forced(actor, batch)
    mask = batch.get(("collector", "mask"))
    loc, scale = joint_map.obs_loc.numpy(), joint_map.obs_scale.numpy()
    rows = {"closed_loop": [], "open_loop_replay": [], "demo_replay": []}
    for i, episode in enumerate(ids):
        n = int(mask[i].sum())
        demo = np.concatenate([batch.get("observation")[i, :n].numpy(),
                               batch.get(("next", "observation"))[i, n - 1 : n].numpy()]) * scale + loc
        demo_close = first(batch.get(("skill", "id"))[i, :n].numpy() >= 2)
        to_command = joint_map.delta_to_command
        runs = {"closed_loop": run_episode(env, seeds[episode], n + margin, actor=actor),
                "open_loop_replay": run_episode(env, seeds[episode], n, commands=to_command(preds[i, :n])),
                "demo_replay": run_episode(env, seeds[episode], n, commands=to_command(batch.get("action")[i, :n]))}
        for name, ep in runs.items():
            m = min(len(ep["states"]), n + 1)
            err = np.abs(ep["states"][:m, :7] - demo[:m, :7]).max(-1)
            rows[name].append({
                "error_rad_at": [round(float(err[min(m - 1, int(q * n))]), 3) for q in (0.25, 0.5, 0.75, 1.0)],
                "diverged_at": first(err > DIVERGED_RAD), "length": n, "phase": phase_reached(ep),
                "first_close": first_close(ep["actions"][:, -1]), "demo_close": demo_close})
    return {name: summarise(r) for name, r in rows.items()}


def summarise(rows: list[dict]) -> dict:
    phases = [r["phase"] for r in rows]
    diverged = [r["diverged_at"] / r["length"] for r in rows if r["diverged_at"] is not None]
    close_lag = [r["first_close"] - r["demo_close"] for r in rows if r["first_close"] is not None]
    return {"episodes": len(rows), "success": phases.count("success"),
            "phases": {p: phases.count(p) for p in PHASES},
            "median_error_rad_at_25_50_75_100pct": np.median([r["error_rad_at"] for r in rows], 0).round(3).tolist(),
            "diverged_fraction": len(diverged) / len(rows),
            "median_divergence_at_fraction_of_demo": float(np.median(diverged)) if diverged else None,
            "median_first_close_minus_demo_close": float(np.median(close_lag)) if close_lag else None,
            "never_closed": sum(r["first_close"] is None for r in rows)}


def evaluate(actor, env, episodes: int, seed: int, max_steps: int) -> dict:
    phases, lags, steps = [], [], []
    for i in range(episodes):
        ep = run_episode(env, seed + i, max_steps, actor=actor)
        phases.append(phase_reached(ep))
        reach, close = first(ep["dist"] < REACH_M), first_close(ep["actions"][:, -1])
        if reach is not None and close is not None:
            lags.append(close - reach)
        if ep["success"].any():
            steps.append(first(ep["success"]) + 1)
    return {"episodes": episodes, "success_rate": phases.count("success") / episodes,
            "phases": {p: phases.count(p) for p in PHASES},
            "median_first_close_minus_first_reach": float(np.median(lags)) if lags else None,
            "closed_before_reaching": sum(lag < 0 for lag in lags),
            "median_steps_to_success": float(np.median(steps)) if steps else None}


def train(dataset, sig, joint_map, args, seed: int) -> tuple[FlatActor, dict]:
    torch.manual_seed(seed)
    actor = FlatActor(sig.state_dim, sig.action_dim, joint_map, hidden_size=args.hidden, num_layers=args.layers,
                      context_dim=sig.context_dim, prev_action=args.prev_action, memoryless=bool(args.memoryless),
                      context_keep=range(sig.robot_state_dim, sig.context_dim) if args.context == "object" else None)
    scale, noise = None, None
    targets = ExpertTargets(joint_map.gain) if args.labels == "expert" else None
    stats = demo_statistics(dataset, targets=targets)
    if not args.raw_units:
        actor.set_statistics(stats)
        scale = stats["action"][1]
    if args.input_noise:
        noise = input_noise_scales(stats, args.input_noise)
    gripper = None
    if args.gripper_targets and targets is None:
        gripper = GripperTargets.from_data(stats, joint_map.gain, (ARM_DOF,), args.gripper_targets)
    batcher = TrajectoryBatcher(dataset, "train", args.batch_size, None, seed=seed)
    start = time.time()
    losses = behaviour_clone(actor, FLAT_DELTA, batcher, updates=args.updates, lr=args.lr, scale=scale,
                             window=args.window, input_noise=noise, gripper=gripper, targets=targets, seed=seed)
    return actor, {"updates": len(losses), "loss_first_last": [losses[0], float(np.mean(losses[-50:]))],
                   "seconds": time.time() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=Path, required=True, help="recorder file (recipes/collect_demos.py)")
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--data-root", type=Path, default=Path("/tmp/bc/datasets"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--hidden", type=int, default=None, help="default: the recipe's bc/model sizes")
    parser.add_argument("--layers", type=int, default=None)
    parser.add_argument("--updates", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--window", type=int, default=None, help="train on random windows of this many steps")
    parser.add_argument("--prev-action", type=int, choices=(0, 1), default=None,
                        help="feed a_{t-1} to the actor (default: the recipe's flat_actor.prev_action)")
    parser.add_argument("--context", choices=("object", "all"), default=None,
                        help="context the actor reads (default: the recipe's flat_actor.context)")
    parser.add_argument("--input-noise", type=float, default=None,
                        help="BC input noise, in units of each input's std (default: the recipe's bc.input_noise)")
    parser.add_argument("--gripper-targets", type=float, default=None,
                        help="gripper direction targets with this threshold, in gripper-change stds; 0: off "
                             "(default: the recipe's bc.gripper_targets)")
    parser.add_argument("--memoryless", type=int, choices=(0, 1), default=None,
                        help="1: no recurrent state (default: the recipe's flat_actor.memoryless)")
    parser.add_argument("--labels", choices=("realised", "expert"), default=None,
                        help="BC targets: the realised state differences, or the expert's commands as state "
                             "differences (needs expert_actions in the file; default: the recipe's bc.labels)")
    parser.add_argument("--raw-units", action="store_true", help="no input/target standardisation (before the fix)")
    parser.add_argument("--sorted-context", action="store_true", help="env context in sorted key order (the old bug)")
    parser.add_argument("--gripper-deadband", type=float, default=None, help="default: the recipe's env value")
    parser.add_argument("--old", action="store_true", help="everything as flat_il did before the fix")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes")
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--demo-episodes", type=int, default=10, help="held-out demos rolled out from their seeds")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = recipe_config(args.task, args.max_steps)
    if args.old:
        args.raw_units = args.sorted_context = True
        args.hidden, args.layers, args.updates, args.batch_size, args.lr = 128, 8, 2000, 16, 1e-3
    for name, value in (("hidden", cfg.model.hidden_size), ("layers", cfg.model.num_layers),
                        ("updates", cfg.bc.updates), ("batch_size", cfg.bc.batch_size), ("lr", cfg.bc.lr)):
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.prev_action is None:
        args.prev_action = True if args.old else cfg.flat_actor.get("prev_action", True)
    args.prev_action = bool(args.prev_action)
    if args.gripper_targets is None:
        args.gripper_targets = 0.0 if args.old else cfg.bc.get("gripper_targets", 0.0)
    if args.input_noise is None:
        args.input_noise = 0.0 if args.old else cfg.bc.get("input_noise", 0.0)
    if args.memoryless is None:
        args.memoryless = 0 if args.old else int(cfg.flat_actor.get("memoryless", False))
    if args.labels is None:
        args.labels = "realised" if args.old else cfg.bc.get("labels", "realised")
    if args.context is None:
        args.context = "all" if args.old else cfg.flat_actor.get("context", "all")
    if args.window is None and not args.old:
        args.window = cfg.bc.get("window")
    dataset, seeds = open_demos(cfg, args.demos, args.data_root)
    base = RobosuiteEnv(**env_kwargs(cfg), seed=args.eval_seed)
    sig = env_signature(base, cfg)
    deadband = args.gripper_deadband if args.gripper_deadband is not None else cfg.env.get("gripper_deadband", 0.0)
    joint_map = replace(check_dataset(dataset, sig, "demos"), gripper_deadband=0.0 if args.old else deadband)
    print(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                      "train_demos": len(dataset.split_ids("train")), "test_demos": len(dataset.split_ids("test"))}))
    results = []
    for seed in args.seeds:
        actor, info = train(dataset, sig, joint_map, args, seed)
        env = make_env(env_kwargs(cfg), joint_map, actor.make_tensordict_primer(), base=base)
        if args.sorted_context:
            env.transform[2].in_keys = sorted(env.transform[2].in_keys)  # torchrl's default order
        out = {"seed": seed, "bc": info, "heldout": heldout_errors(actor, dataset, joint_map,
                                                                    ExpertTargets(joint_map.gain) if args.labels == "expert" else None),
               "demo_rollouts": demo_rollouts(actor, env, dataset, seeds, joint_map, args.demo_episodes, 30),
               "eval": evaluate(actor, env, args.episodes, args.eval_seed, args.max_steps)}
        print(json.dumps(out), flush=True)
        results.append(out["eval"]["success_rate"])
    print(json.dumps({"task": args.task, "success_rate_per_seed": results, "mean": float(np.mean(results)),
                      "std": float(np.std(results)), "episodes_per_seed": args.episodes}))


if __name__ == "__main__":
    main()
