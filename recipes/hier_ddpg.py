"""Fine-tune learned skills with DDPG on a robosuite task, or train the paper's RL baselines.

    python recipes/hier_ddpg.py method=tvi checkpoint=outputs/tvi_offline/lift env.task=Lift
    python recipes/hier_ddpg.py method=flat_rl env.task=Lift train=smoke
    python recipes/hier_ddpg.py method=flat_il checkpoint=<TVI run>      # BC on its demos, then DDPG
    python recipes/hier_ddpg.py run_dir=outputs/x resume=true            # continue an interrupted run

Methods: tvi (η, π from the checkpoint), flat_rl, flat_il, hrl (random η, π), hrl_init (π
behaviour-cloned with z = 0, random η); see docs/hier_ddpg.md. Results: ``<run_dir>/metrics.json``
(N seeded deterministic evaluation episodes every ``eval.every_frames``) and
``<run_dir>/learning_curve.png``; ``<run_dir>/state.pt`` + ``replay_buffer/`` for ``resume=true``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from hier_ddpg_utils import (
    IMITATION_INITIALISED,
    check_config,
    env_factory,
    env_kwargs,
    env_signature,
    load_replay_buffer,
    make_collector,
    make_device,
    make_exploration,
    make_demo_buffer,
    make_loss,
    make_models,
    make_optimizers,
    make_replay_buffer,
)

from tvirl.checkpoint import load_checkpoint, save_checkpoint
from tvirl.envs import RobosuiteEnv
from tvirl.rl import CollectorWorkerError, Evaluator, batches
from tvirl.rl.ddpgfd import (AnnealedWeight, anchor_loss, bc_command_loss, critic_return_loss, mix_batches,
                             normalised_actor_loss)
from tvirl.rl.curves import plot_learning_curves


@hydra.main(config_path="conf/hier_ddpg", config_name="hier_ddpg", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        check_config(cfg)
        run(cfg)
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as err:
        sys.exit(f"error: {err}")


def run(cfg: DictConfig) -> None:
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = make_device(cfg.device)
    run_dir = Path(cfg.run_dir)
    state_path, buffer_dir, metrics_path = run_dir / "state.pt", run_dir / "replay_buffer", run_dir / "metrics.json"
    if state_path.exists() and not cfg.resume:
        raise FileExistsError(f"{state_path} exists: pass resume=true to continue, or another run_dir")
    if cfg.resume and not state_path.exists():
        raise FileNotFoundError(f"resume=true but {state_path} does not exist")

    run_dir.mkdir(parents=True, exist_ok=True)
    base_env = RobosuiteEnv(**env_kwargs(cfg), seed=cfg.eval.seed)  # seeded from its first reset on
    models = make_models(cfg, env_signature(base_env, cfg), device)
    actor = models.actor
    env_fn = env_factory(cfg, models.joint_map, actor.make_tensordict_primer(), seed=cfg.seed)
    eval_env = env_fn(base=base_env)
    policy = make_exploration(cfg, actor, eval_env.action_spec, device)
    loss, target_updater = make_loss(cfg, models)
    actor_optim, critic_optim = make_optimizers(cfg, loss)
    buffer = make_replay_buffer(cfg, device)
    evaluator = Evaluator(eval_env, cfg.eval.episodes, cfg.env.max_steps, cfg.eval.seed, critic=models.critic,
                          gamma=cfg.loss.gamma)
    demo_buffer = make_demo_buffer(cfg, models, eval_env, device)
    bc_weight = AnnealedWeight(cfg.ddpgfd.bc_weight, cfg.ddpgfd.bc_anneal_updates)
    frames, history, updates_done = 0, [], 0
    # the imitation weights the actor is anchored to (ddpgfd.anchor_weight), before any RL update; a random
    # start (flat_rl, hrl, hrl_init's η) is nothing to keep
    anchored_method = cfg.ddpgfd.anchor_weight and cfg.method in IMITATION_INITIALISED
    anchor = loss.actor_network_params.detach().clone() if anchored_method else None
    if cfg.resume:
        state = load_checkpoint(state_path, device)
        for key in ("method", "checkpoint"):
            if state["config"].get(key) != cfg.get(key):
                raise ValueError(f"{state_path} was made with {key}={state['config'].get(key)!r}, not {cfg.get(key)!r}")
        if state["config"]["env"] != OmegaConf.to_container(cfg.env, resolve=True):
            raise ValueError(f"{state_path} was made with env {state['config']['env']}, not {dict(cfg.env)}")
        loss.load_state_dict(state["loss"])
        policy.load_state_dict(state["policy"])
        actor_optim.load_state_dict(state["actor_optim"])
        critic_optim.load_state_dict(state["critic_optim"])
        buffer = load_replay_buffer(cfg, OmegaConf.create(state["config"]), buffer_dir, device)
        frames, history = int(state["frames"]), list(state["history"])
        updates_done = int(state.get("updates", 0))
        anchor = None if state.get("anchor") is None else TensorDict(state["anchor"]).unflatten_keys("/").to(device)
        torch.set_rng_state(state["rng"])
        print(f"resumed {run_dir} at {frames} frames ({len(buffer)} transitions in the replay buffer)")

    def save() -> None:
        buffer.dumps(buffer_dir)
        save_checkpoint({"loss": loss.state_dict(), "policy": policy.state_dict(),
                         "actor_optim": actor_optim.state_dict(), "critic_optim": critic_optim.state_dict(),
                         "frames": frames, "updates": updates_done, "history": history, "rng": torch.get_rng_state(),
                         "anchor": None if anchor is None else anchor.flatten_keys("/").to_dict(),
                         "config": OmegaConf.to_container(cfg, resolve=True),
                         "model": models.info["model"]}, state_path)  # TVIModelConfig.to_dict() of the actor

    def record(train: dict) -> None:
        history.append({"frames": frames, **train, **evaluator(actor)})
        write_results(cfg, models.info, history, metrics_path, run_dir)
        print(json.dumps(history[-1]))

    if frames == 0:  # the initialised actor's evaluation (all of a before-RL run: collector.total_frames=0)
        if demo_buffer is not None and cfg.ddpgfd.critic_pretrain_updates:
            pretrain_critic(cfg, loss, demo_buffer, critic_optim, device)
        record({})
    remaining = cfg.collector.total_frames - frames
    if remaining < cfg.collector.frames_per_batch:
        print(f"nothing left to do: {frames} of {cfg.collector.total_frames} frames done; results in {run_dir}")
        return
    collector = make_collector(cfg, env_fn, policy, remaining)
    collector.set_seed(cfg.seed + frames)
    print(f"{cfg.method} on {cfg.env.task}: {cfg.collector.total_frames} frames, {cfg.collector.num_workers} "
          f"worker(s), device {device}; model {models.info['model']}")
    next_eval = (frames // cfg.eval.every_frames + 1) * cfg.eval.every_frames
    next_save = (frames // cfg.checkpoint_every_frames + 1) * cfg.checkpoint_every_frames
    start, start_frames, train = time.time(), frames, {}
    try:
        for data in batches(collector, cfg.collector.num_workers):  # [workers, steps]: one row per env
            buffer.extend(data.to(device))
            frames += data.numel()
            policy[-1].step(data.numel())
            done = data.get(("next", "done")).squeeze(-1)
            if done.any():
                train["train/episode_reward"] = float(data.get(("next", "episode_reward"))[done].mean())
            if frames >= cfg.collector.warmup_frames:
                for _ in range(max(1, int(data.numel() * cfg.optim.updates_per_frame))):
                    train_actor = updates_done >= cfg.optim.actor_warmup_updates
                    batch, bc = buffer.sample().to(device), None
                    if demo_buffer is not None:
                        demo = demo_buffer.sample().to(device)
                        batch = mix_batches(batch, demo)
                        weight = bc_weight(updates_done - cfg.optim.actor_warmup_updates)
                        if train_actor and weight > 0:
                            slices = demo.reshape(-1, cfg.replay_buffer.sequence_length)
                            critic = loss.value_network if cfg.ddpgfd.q_filter else None
                            bc = weight * bc_command_loss(models.actor, slices, cfg.replay_buffer.burn_in, critic)
                    anchored = (cfg.ddpgfd.anchor_weight * anchor_loss(loss.actor_network_params, anchor)
                                if anchor is not None and train_actor else None)
                    losses = update(cfg, loss, batch, actor_optim, critic_optim, train_actor, bc, anchored)
                    if demo_buffer is not None:
                        losses["train/bc_weight"] = weight if train_actor else 0.0
                    target_updater.step()
                    updates_done += 1
                train.update({k: float(v) for k, v in losses.items()})
                collector.update_policy_weights_()
            if frames >= next_eval or frames >= cfg.collector.total_frames:
                train["train/fps"] = (frames - start_frames) / max(time.time() - start, 1e-9)  # incl. updates, evals
                train["train/updates"] = updates_done
                record(dict(train))
                next_eval += cfg.eval.every_frames
            if frames >= next_save or frames >= cfg.collector.total_frames:
                save()
                next_save += cfg.checkpoint_every_frames
    except CollectorWorkerError as err:
        collector.shutdown()
        last = (f"the last checkpoint {state_path} is intact (resume=true continues)" if state_path.exists()
                else "no checkpoint was written yet")
        sys.exit(f"error: {err} at {frames} frames; the run stopped, {last}")
    collector.shutdown()
    eval_env.close()
    print(f"results in {run_dir}")


def update(cfg, loss, batch, actor_optim, critic_optim, train_actor: bool = True, bc=None, anchored=None) -> dict:
    """One DDPG step: both losses are backpropagated before either optimiser steps (the actor
    loss reads a detached copy of the critic, the critic's target the target networks). With
    ``train_actor=False`` (critic warm-up) only the critic learns. Added to the actor loss: ``bc``,
    DDPGfD's weighted BC term (``ddpgfd.bc_weight``), and ``anchored``, the weighted pull to the
    imitation weights (``ddpgfd.anchor_weight``); ``ddpgfd.q_alpha`` normalises the Q term by its
    batch mean (TD3+BC)."""
    values = loss(batch)
    actor_optim.zero_grad()
    critic_optim.zero_grad()
    actor_loss = values["loss_actor"]
    if cfg.ddpgfd.q_alpha is not None:  # TD3+BC: −α Q / mean |Q|
        actor_loss = normalised_actor_loss(actor_loss, cfg.ddpgfd.q_alpha)
    for term in (bc, anchored):
        actor_loss = actor_loss + (term if term is not None else 0.0)
    total = values["loss_value"] + (actor_loss if train_actor else 0.0)
    total.backward()
    for optim in (critic_optim, actor_optim) if train_actor else (critic_optim,):
        params = [p for group in optim.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
        optim.step()
    out = {"train/loss_value": values["loss_value"].detach(), "train/loss_actor": values["loss_actor"].detach(),
           "train/pred_value": values["pred_value"].detach().mean()}
    if bc is not None:
        out["train/loss_bc"] = bc.detach()
    if anchored is not None:
        out["train/loss_anchor"] = anchored.detach()
    return out


def pretrain_critic(cfg, loss, demo_buffer, critic_optim, device) -> None:
    """DDPGfD's critic pretraining: ``ddpgfd.critic_pretrain_updates`` critic-only steps regressing
    Q(s_t, a_t) on the demonstrations' discounted return-to-go, before the actor moves; the target
    critic then starts from the pretrained one."""
    critic, first, last = loss.value_network, None, None
    for _ in range(cfg.ddpgfd.critic_pretrain_updates):
        value = critic_return_loss(critic, demo_buffer.sample().to(device))
        critic_optim.zero_grad()
        value.backward()
        torch.nn.utils.clip_grad_norm_([p for g in critic_optim.param_groups for p in g["params"]], cfg.optim.grad_clip)
        critic_optim.step()
        first = float(value.detach()) if first is None else first
        last = float(value.detach())
    target = loss.target_value_network_params
    with torch.no_grad():
        for key, value in loss.value_network_params.items(True, True):
            target.get(key).data.copy_(value.data)
    print(f"critic pretraining on demonstration returns: {cfg.ddpgfd.critic_pretrain_updates} updates, "
          f"loss {first:.4f} -> {last:.4f}")


def write_results(cfg: DictConfig, info: dict, history: list[dict], path: Path, run_dir: Path) -> None:
    final = history[-1]
    metrics = {"method": cfg.method, "task": cfg.env.task, "seed": cfg.seed, "info": info,
               "final": {k: final[k] for k in ("frames", "eval/reward", "eval/success_rate")}, "history": history}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(metrics, indent=1))
    tmp.replace(path)
    plot_learning_curves({cfg.method: [history]}, run_dir / "learning_curve.png", title=f"{cfg.env.task}: {cfg.method}")


if __name__ == "__main__":
    main()
