"""η → the closed-loop skill policy (``tvi_actor.low_level=skill``) on the robot, before RL.

    python benchmarks/skill_actor.py --checkpoint <TVI run> --demos <recorder file> --task PickPlaceCan \
        [--seeds 0 1 2] [--updates 1000] [--episodes 50] [--eval-seeds 10000] [--max-steps 300] [--mean-code]

For each seed, π (:class:`tvirl.rl.SkillActor`) is cloned on the demos' train split, normalised
with the checkpoint's statistics, with q's MAP options of each demo as its codes
(:func:`tvirl.rl.clone_skill_policy`, the expert's commands as labels where the file holds them),
then η → π runs seeded evaluation episodes (episode i of a block from seed ``eval_seed + i``,
ending at success or the step limit). Prints, per seed and block, the success rate and the
phase each episode reached (none: the grip site never within 2 cm of the object; reach; grasp;
lift; success), as ``benchmarks/bc_diagnosis.py`` does for flat_il. ``--mean-code`` also runs
each cloned π with every option's code replaced by the mean code it was cloned with (the phase
still follows η's options): how much of what π does comes from the skill η chose. ``--codes``: π
is cloned with η's own codes at q's MAP starts (teacher-forced: what it reads at run time; the
default) or with q's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bc_diagnosis import evaluate, recipe_config  # noqa: E402
from hier_ddpg_utils import demo_dataset, env_kwargs, env_signature, make_env  # noqa: E402

from tvirl.envs import RobosuiteEnv  # noqa: E402
from tvirl.rl import ExpertTargets, SkillActor, clone_skill_policy, has_expert_actions  # noqa: E402
from tvirl.rl.skill_actor import demo_option_inputs  # noqa: E402
from tvirl.rl.tvi_init import load_tvi_init  # noqa: E402
from tvirl.data.sampler import TrajectoryBatcher  # noqa: E402


def mean_code(actor: SkillActor, posterior, dataset, codes: str) -> torch.Tensor:
    """The mean over the train demos' steps of the codes π was cloned with."""
    batch = next(iter(TrajectoryBatcher(dataset, "train", 1_000_000, None, shuffle=False)))
    inputs = demo_option_inputs(batch, posterior, actor.option_inputs.decoder, actor.option_inputs.object_dims,
                                actor.high_level if codes == "eta" else None)
    objects = len(actor.option_inputs.object_dims)
    return inputs[batch.get(("collector", "mask"))][:, objects:-1].mean(0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="exact-estimator TVI run dir or checkpoint.pt")
    parser.add_argument("--demos", type=Path, required=True, help="recorder file (recipes/collect_demos.py)")
    parser.add_argument("--task", default="PickPlaceCan")
    parser.add_argument("--data-root", type=Path, default=None, help="stored datasets (default: the data config's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="cloning seeds")
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--hidden", type=int, default=128, help="π's LSTM width (the recipe's model.hidden_size)")
    parser.add_argument("--layers", type=int, default=2, help="π's LSTM depth (the recipe's model.num_layers)")
    parser.add_argument("--code-noise", type=float, default=0.0, help="noise on the codes while cloning (std units)")
    parser.add_argument("--codes", choices=("eta", "q"), default="eta",
                        help="π's codes while cloning: η's teacher-forced codes at q's MAP starts, or q's own")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per block")
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[10_000], help="first seed of each block")
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--mean-code", action="store_true", help="also run π with the mean code (ablation)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = recipe_config(args.task, args.max_steps)
    cfg.data.path = str(args.demos)
    cfg.data.name = f"skill_{args.demos.stem}"
    if args.data_root is not None:
        cfg.data.root = str(args.data_root)
    base = RobosuiteEnv(**env_kwargs(cfg), seed=args.eval_seeds[0])
    sig = env_signature(base, cfg)
    init = load_tvi_init(args.checkpoint, sig)
    dataset = demo_dataset(cfg, init.dataset)  # in the checkpoint's units
    targets = ExpertTargets(init.joint_map.gain) if has_expert_actions(dataset) else None
    hidden, layers = args.hidden, args.layers
    print(json.dumps({"task": args.task, "checkpoint": str(args.checkpoint), "demos": str(args.demos),
                      "train_demos": len(dataset.split_ids("train")), "labels": "expert" if targets else "realised",
                      "pi": [hidden, layers], "cloned_with_codes": args.codes}), flush=True)
    summary: dict[str, list[float]] = {"eta": []}
    for seed in args.seeds:
        torch.manual_seed(seed)
        actor = SkillActor(init.eta, init.pi, init.joint_map, range(sig.robot_state_dim, sig.context_dim),
                           hidden_size=hidden, num_layers=layers)
        start = time.time()
        losses = clone_skill_policy(actor, init.q, dataset, updates=args.updates, batch_size=args.batch_size,
                                    lr=args.lr, targets=targets, codes=args.codes, code_noise=args.code_noise,
                                    seed=seed)
        print(json.dumps({"seed": seed, "bc_loss_first_last50": [round(losses[0], 4), round(float(np.mean(losses[-50:])), 4)],
                          "bc_seconds": round(time.time() - start)}), flush=True)
        codes = {"eta": None}
        if args.mean_code:
            codes["mean_code"] = mean_code(actor, init.q, dataset, args.codes)
        env = make_env(env_kwargs(cfg), init.joint_map, actor.make_tensordict_primer(), base=base)
        for name, fixed in codes.items():
            actor.option_inputs.fixed_code = fixed
            rates = []
            for eval_seed in args.eval_seeds:
                out = evaluate(actor, env, args.episodes, eval_seed, args.max_steps)
                rates.append(out["success_rate"])
                print(json.dumps({"seed": seed, "codes": name, "eval_seed": eval_seed, **out}), flush=True)
            summary.setdefault(name, []).append(float(np.mean(rates)))
    print(json.dumps({"task": args.task, "episodes_per_block": args.episodes, "blocks": len(args.eval_seeds),
                      "success_per_seed": summary,
                      "mean_std": {k: [round(float(np.mean(v)), 3), round(float(np.std(v)), 3)] for k, v in summary.items()}}))


if __name__ == "__main__":
    main()
