"""Factories of the hier_ddpg recipe: env, actors per method, critic, loss, collector, buffer."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path

import h5py
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import (
    CatTensors,
    Compose,
    InitTracker,
    RewardSum,
    TensorDictPrimer,
    TransformedEnv,
)
from torchrl.modules import OrnsteinUhlenbeckProcessModule
from torchrl.objectives import SoftUpdate

from tvirl.data.readers.hdf5io import demo_names
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import DemonstrationDataset, dataset_name, load_dataset
from tvirl.envs import ACTION_DIM, TASKS, RobosuiteEnv, get_task
from tvirl.modules import make_tvi_modules, model_config_from_hydra
from tvirl.rl import (
    ARM_DOF,
    PI_DELTA,
    DeterministicActor,
    EnvSignature,
    ExpertTargets,
    FlatActor,
    GripperTargets,
    HierarchicalActor,
    JointSpaceMap,
    OptionGoals,
    PreviousStateDifference,
    SegmentalActor,
    SequenceDDPGLoss,
    SkillActor,
    behaviour_clone,
    check_dataset,
    clone_skill_policy,
    demo_statistics,
    has_expert_actions,
    input_noise_scales,
    load_tvi_init,
    make_critic,
    require_ray,
)
from tvirl.rl import make_collector as make_backend_collector
from tvirl.rl.ddpgfd import replay_demonstrations

METHODS = ("tvi", "flat_rl", "flat_il", "hrl", "hrl_init")
HIERARCHICAL = ("tvi", "hrl", "hrl_init")
IMITATION_INITIALISED = ("tvi", "flat_il")  # the whole actor starts from the demos: ddpgfd.anchor_weight holds it there
BC_LABELS = ("auto", "realised", "expert")  # bc.labels: auto = expert where the demos hold the expert's commands


def make_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def check_config(cfg: DictConfig) -> None:
    """Refuse unknown methods/tasks and missing inputs before anything is built."""
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; expected one of {list(METHODS)}")
    if cfg.env.task not in TASKS:
        raise ValueError(f"unknown task {cfg.env.task!r}; expected one of {sorted(TASKS)}")
    if cfg.optim.get("freeze_high_level", False) and cfg.method not in HIERARCHICAL:
        raise ValueError(f"optim.freeze_high_level=true freezes η: it needs a hierarchical method, not {cfg.method}")
    if cfg.method == "tvi" and not cfg.checkpoint:
        raise ValueError("method=tvi needs checkpoint=<TVI run dir or checkpoint.pt>")
    if cfg.method in ("flat_il", "hrl_init") and not (cfg.checkpoint or cfg.data.path):
        raise ValueError(f"method={cfg.method} needs demonstrations: data=<data config> or a checkpoint=<TVI run> "
                         "whose dataset is used")
    rb = cfg.replay_buffer
    if not 0 <= rb.burn_in < rb.sequence_length <= rb.batch_size:
        raise ValueError(f"need 0 <= replay_buffer.burn_in < sequence_length <= batch_size, got {rb.burn_in}, "
                         f"{rb.sequence_length}, {rb.batch_size}")
    if rb.sequence_length > cfg.env.max_steps:
        raise ValueError(f"replay_buffer.sequence_length {rb.sequence_length} is longer than an episode "
                         f"(env.max_steps {cfg.env.max_steps})")
    fd = cfg.ddpgfd
    if fd.q_alpha is not None and not fd.q_alpha > 0:
        raise ValueError(f"ddpgfd.q_alpha must be null or > 0, got {fd.q_alpha}")
    if fd.anchor_weight < 0:
        raise ValueError(f"ddpgfd.anchor_weight must be >= 0, got {fd.anchor_weight}")
    if fd.demos < 0 or not 0 < fd.demo_fraction <= 1 or fd.bc_weight < 0 or fd.critic_pretrain_updates < 0:
        raise ValueError(f"need ddpgfd.demos >= 0, 0 < ddpgfd.demo_fraction <= 1, ddpgfd.bc_weight >= 0 and "
                         f"ddpgfd.critic_pretrain_updates >= 0, got {dict(fd)}")
    c = cfg.collector
    if c.frames_per_batch < 1 or (c.total_frames != 0 and c.total_frames < c.frames_per_batch):
        raise ValueError("collector.total_frames must be 0 (initialise and evaluate only: before RL) or "
                         f">= collector.frames_per_batch >= 1, got {c.total_frames} and {c.frames_per_batch}")
    if cfg.collector.get("backend", "local") == "ray":
        require_ray()  # one line naming the extra, before anything is built


# ----------------------------------------------------------------------------- env
def env_kwargs(cfg: DictConfig) -> dict:
    e = cfg.env
    return {"task": e.task, "robot": e.robot, "max_steps": e.max_steps, "reward_shaping": e.reward_shaping,
                "max_joint_velocity": e.max_joint_velocity, "control_freq": e.control_freq}


def env_signature(env: RobosuiteEnv, cfg: DictConfig) -> EnvSignature:
    """What offline artefacts must match: the env's dims (context = robot + object state), task, rates."""
    spec = env.observation_spec
    context_dim = spec["robot_state"].shape[-1] + spec["object_state"].shape[-1]
    return EnvSignature(cfg.env.task, get_task(cfg.env.task).task_id, spec["observation"].shape[-1], ACTION_DIM,
                        context_dim, float(cfg.env.control_freq), float(cfg.env.max_joint_velocity),
                        float(cfg.env.gripper_step), spec["robot_state"].shape[-1])


def make_env(kwargs: dict, joint_map: JointSpaceMap, primer: TensorDictPrimer, seed: int | None = None,
             base: RobosuiteEnv | None = None) -> TransformedEnv:
    """robosuite env in the dataset's units: normalised observation, ``context`` (robot + object
    state), realised ``prev_action``, the actor's recurrent state primer, episode rewards."""
    env = TransformedEnv(base if base is not None else RobosuiteEnv(**kwargs, seed=seed), Compose(
        InitTracker(),
        joint_map.observation_norm(),
        CatTensors(["robot_state", "object_state"], "context", del_keys=False, sort=False),  # the datasets' order
        PreviousStateDifference(),
        primer.clone(),
        RewardSum(),
    ))
    if seed is not None:
        env.set_seed(seed)
    return env


def env_factory(cfg: DictConfig, joint_map: JointSpaceMap, primer: TensorDictPrimer, seed: int | None = None):
    return functools.partial(make_env, env_kwargs(cfg), joint_map, primer, seed)


# -------------------------------------------------------------------------- models
@dataclass
class Models:
    actor: TensorDictModuleBase        # deterministic actor (step mode), writes "action"
    critic: TensorDictModuleBase
    joint_map: JointSpaceMap
    dataset: DemonstrationDataset | None
    info: dict


def demo_dataset(cfg: DictConfig, tvi_dataset: DemonstrationDataset | None) -> DemonstrationDataset | None:
    """``data.path``'s demonstrations, else the checkpoint's. With a checkpoint they are normalised
    with *its* fitted statistics (stored as ``<name>-in-<checkpoint dataset>``): the env's
    observations are, so every actor's inputs keep one unit."""
    if not cfg.data.path:
        return tvi_dataset
    data = OmegaConf.to_container(cfg.data, resolve=True)
    if tvi_dataset is not None:
        data["name"] = f"{dataset_name(data)}-in-{tvi_dataset.dataset_id}"
        data["preprocessing"] = tvi_dataset.metadata["preprocessing"]
    return load_dataset(data)


def make_models(cfg: DictConfig, sig: EnvSignature, device: torch.device) -> Models:
    """The method's actor (initialised as the method says) and a fresh critic; every method gets
    the same sizes (a REINFORCE checkpoint's when one is given, else ``cfg.model``)."""
    tvi = load_tvi_init(cfg.checkpoint, sig) if cfg.checkpoint else None
    dataset = demo_dataset(cfg, tvi.dataset if tvi else None)
    if tvi is not None:
        joint_map, model = tvi.joint_map, tvi.model
        if dataset is not tvi.dataset:
            check_dataset(dataset, sig, "data")
    else:
        kw = {"state_dim": sig.state_dim, "control_freq": sig.control_freq,
                  "max_joint_velocity": sig.max_joint_velocity, "gripper_step": sig.gripper_step}
        joint_map = check_dataset(dataset, sig, "data") if dataset is not None else JointSpaceMap.identity(**kw)
        dims = {"observation_dim": sig.state_dim, "action_dim": sig.action_dim, "context_dim": sig.context_dim,
                "num_tasks": 0}
        model = model_config_from_hydra({"model": cfg.model}, dims)
    joint_map = dataclasses.replace(joint_map, gripper_deadband=float(cfg.env.gripper_deadband))
    # the LSTM policies cloned here (flat actors, the skill π): an exact checkpoint's sizes are q's and η's, with no
    # recurrent π to match, so they take cfg.model's; a REINFORCE checkpoint's π sets them for every method
    policy_size = (model.hidden_size, model.num_layers)
    if tvi is not None and tvi.exact:
        policy_size = (cfg.model.hidden_size or model.hidden_size, cfg.model.num_layers or model.num_layers)
    if cfg.bc.labels not in BC_LABELS:
        raise ValueError(f"bc.labels={cfg.bc.labels!r}; expected one of {BC_LABELS}")
    targets = None
    if dataset is not None and (cfg.bc.labels == "expert" or (cfg.bc.labels == "auto" and has_expert_actions(dataset))):
        targets = ExpertTargets(joint_map.gain)
    stats = demo_statistics(dataset, targets=targets) if dataset is not None else {}
    info = {"model": model.to_dict(), "normalisation": "dataset" if (tvi or dataset) else "identity",
            "policy_size": list(policy_size)}  # [hidden, layers] of the flat / skill LSTM policies
    if cfg.method in HIERARCHICAL:
        if cfg.method == "tvi":
            eta, pi = tvi.eta, tvi.pi
        else:
            _, pi, eta = make_tvi_modules(model, action_key=PI_DELTA)
        if model.estimator == "exact":  # π is the exact estimator's option model: played closed loop
            if cfg.method == "hrl_init":
                raise ValueError("method=hrl_init behaviour-clones a recurrent π with z = 0; the checkpoint's π is the "
                                 "exact estimator's option model (use method=tvi or hrl, or a preset=paper checkpoint)")
            t = cfg.tvi_actor
            if t.low_level not in ("auto", "plan", "skill"):
                raise ValueError(f"tvi_actor.low_level must be auto, plan or skill, got {t.low_level!r}")
            if t.option_end not in ("auto", "planned", "eta"):
                raise ValueError(f"tvi_actor.option_end must be auto, planned or eta, got {t.option_end!r}")
            planned = t.option_end == "planned" or (t.option_end == "auto" and hasattr(pi, "planned_length"))
            if t.goals not in ("auto", True, False):
                raise ValueError(f"tvi_actor.goals must be auto, true or false, got {t.goals!r}")
            can_goal = cfg.method == "tvi" and tvi is not None and sig.context_dim > 0  # demos' goals: tvi only
            if t.goals is True and not can_goal:
                raise ValueError("tvi_actor.goals=true needs method=tvi (its checkpoint's q and demos) and a task context")
            can_skill = cfg.method == "tvi" and sig.context_dim > sig.robot_state_dim  # q's options, object state
            if t.low_level == "skill" or (t.low_level == "auto" and can_skill):
                if not can_skill:
                    raise ValueError("tvi_actor.low_level=skill clones π on q's options and reads the object state: "
                                     f"it needs method=tvi and a task with objects (method={cfg.method}, task "
                                     f"{sig.task}: {sig.context_dim - sig.robot_state_dim} object-state entries)")
                hidden, layers = t.skill_size or policy_size
                actor = SkillActor(eta, pi, joint_map, range(sig.robot_state_dim, sig.context_dim),
                                   hidden_size=int(hidden), num_layers=int(layers))
            else:
                goals = OptionGoals.from_demonstrations(tvi.q, tvi.dataset) if can_goal and t.goals else None
                actor = SegmentalActor(eta, pi, joint_map, arm_gain=t.arm_gain, gripper_gain=t.gripper_gain,
                                       reanchor=t.reanchor, replan_every=t.replan_every, gripper_latch=t.gripper_latch,
                                       planned_termination=planned, goals=goals)
            info["tvi_actor"] = OmegaConf.to_container(t, resolve=True)
        else:
            actor = HierarchicalActor(eta, pi, joint_map)
    else:
        objects = range(sig.robot_state_dim, sig.context_dim) if cfg.flat_actor.context == "object" else None
        actor = FlatActor(sig.state_dim, sig.action_dim, joint_map, hidden_size=policy_size[0],
                          num_layers=policy_size[1], context_dim=model.context_dim,
                          prev_action=cfg.flat_actor.prev_action, context_keep=objects,
                          memoryless=cfg.flat_actor.memoryless)
        actor.set_statistics(stats)  # the demonstrations' input/output scales (identity without data)
    actor = actor.to(device)
    if cfg.method in ("flat_il", "hrl_init") and not cfg.resume:
        batcher = TrajectoryBatcher(dataset, "train", cfg.bc.batch_size, None, seed=cfg.seed, device=device)
        if cfg.method == "flat_il":
            target, every = actor, 1
        else:  # π alone (z = 0), with an option starting every min length steps of η's bounds
            target, every = actor.low_level, actor.option_lengths.min
        gripper = GripperTargets.from_data(stats, joint_map.gain, tuple(range(ARM_DOF, sig.action_dim)),
                                           cfg.bc.gripper_targets) if cfg.bc.gripper_targets and not targets else None
        losses = behaviour_clone(target, actor.delta_key, batcher, updates=cfg.bc.updates, lr=cfg.bc.lr,
                                 option_length=every, scale=stats["action"][1], window=cfg.bc.window,
                                 input_noise=input_noise_scales(stats, cfg.bc.input_noise), seed=cfg.seed,
                                 gripper=gripper, targets=targets, lr_schedule=cfg.bc.lr_schedule)
        info["bc_loss"] = [losses[0], losses[-1]]
        print(f"behaviour cloning ({cfg.method}): {len(losses)} updates, loss {losses[0]:.4f} -> {losses[-1]:.4f}")
    if isinstance(actor, SkillActor) and not cfg.resume:  # π cloned on the demos over q's MAP options
        losses = clone_skill_policy(actor, tvi.q, dataset, updates=cfg.bc.updates, batch_size=cfg.bc.batch_size,
                                    lr=cfg.bc.lr, targets=targets, code_noise=cfg.tvi_actor.code_noise,
                                    lr_schedule=cfg.bc.lr_schedule, seed=cfg.seed)
        info["bc_loss"] = [losses[0], losses[-1]]
        print(f"behaviour cloning (tvi skill policy): {len(losses)} updates, loss {losses[0]:.4f} -> {losses[-1]:.4f}")
    critic = make_critic([sig.state_dim, sig.action_dim, sig.context_dim], sig.action_dim,
                         hidden=cfg.critic.hidden_size, layers=cfg.critic.num_layers).to(device)
    return Models(DeterministicActor(actor), critic, joint_map, dataset, info)


def make_exploration(cfg: DictConfig, actor: TensorDictModuleBase, action_spec, device) -> TensorDictSequential:
    """Actor + OU noise on the env command (the DDPG paper's θ=0.15, σ=0.2, dt=1)."""
    x = cfg.exploration
    ou = OrnsteinUhlenbeckProcessModule(spec=action_spec, theta=x.theta, sigma=x.sigma, dt=x.dt,
                                        eps_init=x.eps_init, eps_end=x.eps_end,
                                        annealing_num_steps=x.annealing_frames, device=device)
    return TensorDictSequential(actor, ou)


def make_loss(cfg: DictConfig, models: Models) -> tuple[SequenceDDPGLoss, SoftUpdate]:
    """DDPG with target actor and critic (TD(0), bootstrapping through truncation, not termination)
    on slices of ``replay_buffer.sequence_length`` steps, the first ``burn_in`` outside the actor loss."""
    rb = cfg.replay_buffer
    loss = SequenceDDPGLoss(models.actor, models.critic, sequence_length=rb.sequence_length, burn_in=rb.burn_in,
                            loss_function=cfg.loss.loss_function, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=cfg.loss.gamma)
    return loss, SoftUpdate(loss, tau=cfg.loss.tau)


HIGH_LEVEL_PARAMS = "actor.module.0."  # η: the first module of every hierarchical actor (under DeterministicActor)


def make_optimizers(cfg: DictConfig, loss: SequenceDDPGLoss) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
    """Adam for the actor (without η's weights where ``optim.freeze_high_level``) and the critic."""
    o = cfg.optim
    params = loss.actor_network_params.flatten_keys()
    if o.get("freeze_high_level", False):  # check_config refused it for the flat methods
        params = params.select(*(k for k in params.keys() if not k.startswith(HIGH_LEVEL_PARAMS)))
    actor = torch.optim.Adam(params.values(), lr=o.actor_lr)
    critic = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=o.critic_lr,
                              weight_decay=o.critic_weight_decay)
    return actor, critic


def make_replay_buffer(cfg: DictConfig, device: torch.device) -> TensorDictReplayBuffer:
    """A ``[steps, workers]`` storage (extend with ``[workers, steps]`` batches) sampled as slices of
    ``sequence_length`` consecutive steps of one episode; ``batch_size`` counts transitions.

    Its capacity is ``replay_buffer.size`` or the run's whole budget if smaller: the storage is
    allocated (and saved for ``resume``) at full capacity, several kB per transition with the
    recurrent states, so a 1e6 buffer for a 3,000-step run would write gigabytes."""
    rb = cfg.replay_buffer
    capacity = buffer_capacity(cfg)
    sampler = SliceSampler(slice_len=rb.sequence_length, traj_key=("collector", "traj_ids"), strict_length=True)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity, device=device, ndim=2), sampler=sampler,
                                  batch_size=rb.batch_size // rb.sequence_length * rb.sequence_length)


def buffer_capacity(cfg: DictConfig) -> int:
    """Transitions the run can collect: the budget plus one batch of overshoot, at most ``replay_buffer.size``."""
    return min(cfg.replay_buffer.size, cfg.collector.total_frames + cfg.collector.frames_per_batch)


def load_replay_buffer(cfg: DictConfig, saved_cfg: DictConfig, path, device: torch.device) -> TensorDictReplayBuffer:
    """The buffer a run with ``saved_cfg`` saved at ``path``, grown to this run's capacity when
    ``resume`` raised the budget (a buffer smaller than its budget never wrapped, so its
    ``[workers, steps]`` contents are in time order)."""
    saved = make_replay_buffer(saved_cfg, device)
    saved.loads(path)
    if buffer_capacity(saved_cfg) == buffer_capacity(cfg):
        return saved
    buffer = make_replay_buffer(cfg, device)
    buffer.extend(saved[:])
    return buffer


def make_collector(cfg: DictConfig, env_fn, policy, frames: int):
    """``collector.backend=local``: ``Collector`` for one worker, ``MultiSyncCollector`` (one process
    per env) otherwise; ``ray``: ``RayCollector`` with one remote ``Collector`` per worker."""
    c = cfg.collector
    return make_backend_collector(env_fn, policy, frames_per_batch=c.frames_per_batch, total_frames=frames,
                                  num_workers=c.num_workers, backend=c.get("backend", "local"),
                                  ray_address=c.get("ray_address"), ray_num_cpus=c.get("ray_num_cpus"))


# ------------------------------------------------------------------------ DDPGfD
def demo_commands(dataset: DemonstrationDataset, count: int) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """``(seed, executed commands, expert commands)`` of the first ``count`` train-split demos of the
    recorder file the dataset was built from (its episode i is the file's i-th demo)."""
    path = dataset.metadata.get("request", {}).get("path")
    if not path or not Path(path).is_file():
        raise FileNotFoundError(f"ddpgfd.demos needs the demonstrations' recorder file (recipes/collect_demos.py); "
                                f"the dataset {dataset.metadata.get('name')} was built from {path!r}")
    ids = dataset.split_ids("train")[:count]
    out = []
    with h5py.File(path, "r") as f:
        names = demo_names(f, path)
        for i in ids:
            g = f["data"][names[i]]
            if "seed" not in g.attrs:
                raise ValueError(f"{path}: data/{names[i]} has no 'seed' attribute; ddpgfd.demos replays demos "
                                 "from their seeds (files of recipes/collect_demos.py)")
            executed = torch.as_tensor(g["actions"][:])
            expert = torch.as_tensor(g["expert_actions"][:]) if "expert_actions" in g else executed
            out.append((int(g.attrs["seed"]), executed, expert))
    return out


def make_demo_buffer(cfg: DictConfig, models: Models, env, device: torch.device) -> TensorDictReplayBuffer | None:
    """DDPGfD's demonstrations in the replay: ``ddpgfd.demos`` train-split demos replayed through
    the run's env with the initial actor in the loop (:func:`tvirl.rl.ddpgfd.replay_demonstrations`),
    in a buffer of their own that every update samples ``ddpgfd.demo_fraction`` of its batch from
    (kept for the whole run); ``None`` when ``ddpgfd.demos`` is 0 or the run has no demonstrations
    (the paper's plain DDPG)."""
    fd, rb = cfg.ddpgfd, cfg.replay_buffer
    if not fd.demos:
        return None
    if models.dataset is None:
        print("ddpgfd: no demonstrations (no checkpoint, no data.path): plain DDPG")
        return None
    demos = replay_demonstrations(env, models.actor, demo_commands(models.dataset, fd.demos), cfg.loss.gamma,
                                  first_traj_id=-(10**6))
    size = max(rb.sequence_length, int(round(rb.batch_size * fd.demo_fraction / rb.sequence_length)) * rb.sequence_length)
    sampler = SliceSampler(slice_len=rb.sequence_length, traj_key=("collector", "traj_ids"), strict_length=True)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(demos.shape[0], device=device), sampler=sampler,
                                    batch_size=size)
    buffer.extend(demos.to(device))
    return buffer
