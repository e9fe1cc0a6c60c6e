"""Why did fine-tuning move the actor? Initial vs fine-tuned actor, and what the critic knows.

    python benchmarks/ddpg_diagnosis.py outputs/hier_ddpg/Lift/tvi/seed0 [--episodes 3]

For a finished ``recipes/hier_ddpg.py`` run (its ``state.pt``) this rebuilds the method's
initial actor exactly as the run did, rolls out the initial and the fine-tuned actor
deterministically from the run's evaluation seeds, and prints per actor: the return, the mean
|arm command| and the fraction of arm commands within 10 % of the bounds. Then it scores the
run's final critic on the *initial* actor's rollouts: its mean Q(s_t, a_t) next to the
discounted return-to-go that actually followed (γ of the run; a timeout cuts it), the mean
norm of ∂Q/∂a over the arm commands (the actor's whole learning signal) and the cosine between
∂Q/∂a and the command (> 0: the critic asks for larger commands).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from hier_ddpg_utils import env_factory, env_kwargs, env_signature, make_loss, make_models  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from tvirl.checkpoint import load_checkpoint  # noqa: E402
from tvirl.envs import ACTION_DIM, RobosuiteEnv  # noqa: E402
from tvirl.rl import saturated_fraction  # noqa: E402

ARM = ACTION_DIM - 1  # the last command is the gripper's


def rollouts(env, actor, seed: int, episodes: int, max_steps: int) -> list:
    out = []
    for i in range(episodes):
        env.set_seed(seed + i)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out.append(env.rollout(max_steps, actor, break_when_any_done=True))
    return out


def actor_summary(runs: list) -> dict:
    commands = torch.cat([r["action"][:, :ARM] for r in runs])
    return {"return": sum(float(r["next", "reward"].sum()) for r in runs) / len(runs),
            "mean_abs_arm_command": float(commands.abs().mean()),
            "saturated_fraction": saturated_fraction(commands)}


def discounted_return_to_go(reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """``G_t = r_t + γ G_{t+1}`` along one episode's ``[T]`` rewards."""
    out, running = torch.empty_like(reward), torch.zeros(())
    for t in range(reward.numel() - 1, -1, -1):
        running = reward[t] + gamma * running
        out[t] = running
    return out


def critic_summary(critic, runs: list, gamma: float) -> dict:
    td = torch.cat([r.select(*critic.in_keys) for r in runs]).clone()
    action = td.get("action").clone().requires_grad_(True)
    td.set("action", action)
    q = critic(td).get("state_action_value").squeeze(-1)
    (grad,) = torch.autograd.grad(q.sum(), action)
    returns = torch.cat([discounted_return_to_go(r["next", "reward"].reshape(-1), gamma) for r in runs])
    cosine = torch.nn.functional.cosine_similarity(grad[:, :ARM], action.detach()[:, :ARM], dim=-1)
    return {"q_mean": float(q.detach().mean()), "return_to_go_mean": float(returns.mean()),
            "grad_norm_arm": float(grad[:, :ARM].norm(dim=-1).mean()), "cosine_grad_command": float(cosine.mean())}


def diagnose(run_dir: Path, episodes: int) -> dict:
    state = load_checkpoint(run_dir / "state.pt", torch.device("cpu"))
    cfg = OmegaConf.create(state["config"])
    torch.manual_seed(cfg.seed)  # the run's seed: a random initial actor is rebuilt as it was
    base = RobosuiteEnv(**env_kwargs(cfg), seed=cfg.eval.seed)
    models = make_models(cfg, env_signature(base, cfg), torch.device("cpu"))
    env = env_factory(cfg, models.joint_map, models.actor.make_tensordict_primer())(base=base)
    initial = rollouts(env, models.actor, cfg.eval.seed, episodes, cfg.env.max_steps)
    loss, _ = make_loss(cfg, models)
    loss.load_state_dict(state["loss"])  # the online actor and critic are the modules' own parameters
    final = rollouts(env, models.actor, cfg.eval.seed, episodes, cfg.env.max_steps)
    env.close()
    return {"run": str(run_dir), "frames": int(state["frames"]), "updates": int(state.get("updates", 0)),
            "initial_actor": actor_summary(initial), "final_actor": actor_summary(final),
            "final_critic_on_initial_actor": critic_summary(models.critic, initial, cfg.loss.gamma)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="hier_ddpg run dirs (with state.pt)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for run_dir in args.runs:
        print(json.dumps(diagnose(run_dir, args.episodes), indent=1), flush=True)


if __name__ == "__main__":
    main()
