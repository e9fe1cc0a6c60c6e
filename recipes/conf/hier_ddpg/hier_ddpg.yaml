# python recipes/hier_ddpg.py method=<tvi|flat_rl|flat_il|hrl|hrl_init> env.task=<Task> [checkpoint=<TVI run>]
#   [train=smoke|paper] [key=value ...]   (train=<name> merges conf/hier_ddpg/train/<name>.yaml first;
#   paper: the paper's plain DDPG and 8-layer actors, the defaults before 2026-12-24)
defaults:
  - /data@data: robosuite    # conf/data/robosuite.yaml (conf/hier_ddpg/data links to ../data)
  - _self_                   # after the data config, so the data entries below override it
  - train: default           # conf/hier_ddpg/train/<name>.yaml (smoke: the pipeline in < 2 min)

method: tvi
checkpoint: null             # TVI run dir or checkpoint.pt: required by tvi; gives every method its sizes,
                             # normalisation and (flat_il, hrl_init) demonstrations
data:                        # demonstrations (flat_il, hrl_init): conf/data/robosuite.yaml, the layout and
  path: null                 # preprocessing TVI learns from (no rescale_gripper: the env's own gripper scale);
  name: robosuite_demos      # path null: the checkpoint's dataset (and its normalisation statistics)
env:
  task: Lift
  robot: Sawyer
  max_steps: 500             # episode length; reaching it truncates (bootstrapped), never terminates
  reward_shaping: true
  max_joint_velocity: 1.0    # rad/s at command 1
  control_freq: 20           # Hz; must match the demonstrations' frame rate
  gripper_step: 0.1          # gripper-value change per step that maps to command 1 (only its sign acts)
  gripper_deadband: 0.0      # |gripper command| below this is sent as 0 (hold; robosuite moves the gripper at full
                             # rate for any nonzero command); 0.01-0.03 changed no success rate measured
                             # (docs/hier_ddpg.md, "Why behaviour cloning failed")
model:                       # actor sizes when no checkpoint is given (a REINFORCE checkpoint's else, for all
                             # methods; with an exact checkpoint the cloned LSTM policies, flat and skill pi, take these):
  estimator: reinforce       # tvirl.modules.TVIModelConfig; the recurrent actors are the REINFORCE model's
  hidden_size: 128           # networks: 2-layer LSTMs of 128 units (8 layers, the paper's, clone worse:
  num_layers: 2              # docs/hier_ddpg.md, "Why behaviour cloning failed"; train=paper); null = the default
  z_dim: 64
  option_length: null
flat_actor:                  # the flat methods' actor (flat_rl, flat_il)
  prev_action: false         # read a_{t-1}? (a cloned policy copies it and drifts in closed loop)
  context: object            # object: read only the object state of the context; all: + robot state
                             # (its joint velocities/accelerations are copied the same way)
  memoryless: false          # true: no recurrent state (a feed-forward policy of the current inputs)
tvi_actor:                   # exact-estimator checkpoints; low_level (below) picks the low level. plan
                             # (tvirl.rl.SegmentalActor), the keys up to gripper_latch: pi's option is a planned state
  arm_gain: 1.0              # path p_k; command delta = (p_{k+1} - p_k) + gain * (p_k - observed s): 0 = open-loop
  gripper_gain: 0.0          # increments, 1 = track the plan (docs/hier_ddpg.md, "The exact estimator's hierarchy")
  reanchor: false            # true: re-draw the option's increment from the observed state every step
  replan_every: null         # k: a new option (eta's code for the observed state) once an option has lasted k steps
  option_end: auto           # planned: an option ends when its code's planned length is over; eta: by eta's
                             # termination head; auto: planned where pi's codes hold a length (primitives), else eta
  gripper_latch: 0.05        # x: gripper command +-1 by the plan's direction where it moves faster than x per step
                             # (env gripper units), held otherwise; null: the plan's own increments (sign noise
                             # opens a gripper closed on an object: Lift oracle 1/10 without, 10/10 with)
  goals: auto                # each option's end moved, closed loop, to where the demos' options end in the task
                             # context (tvirl.rl.OptionGoals: e.g. the gripper relative to the object); auto: on
                             # for method=tvi where the task has a context, false: the plan alone
  low_level: auto            # skill: a recurrent pi of (state, object state, eta's option code, its phase) cloned on
                             # the demos over q's MAP options, reading eta's codes (tvirl.rl.SkillActor; bc.* settings;
                             # closes the loop on the object; wants noise-injected demos, data.path); plan: pi's option
                             # drawn as a joint path and tracked (the keys above; train=paper); auto: skill for
                             # method=tvi on a task with objects, else plan
  code_noise: 0.0            # skill: Gaussian noise on the codes while cloning, in units of their std
  skill_size: null           # skill: [hidden, layers] of pi's LSTM; null: model.hidden_size x num_layers (flat_il's)
critic:
  hidden_size: 256
  num_layers: 2
collector:
  total_frames: 5000         # env-step budget (the grid's, docs/hier_ddpg.md; train=paper: 100,000); 0: initialise
  frames_per_batch: 500      # (BC, checkpoint), evaluate once, stop (before RL)
  warmup_frames: 500         # frames collected (with the exploring policy) before the first update
  num_workers: 1             # envs; local backend: >1 is a MultiSyncCollector, one process per env
  backend: local             # local (this machine) | ray: torchrl's RayCollector, one Collector per worker
                             # on a Ray cluster (pip install -e ".[ray]"; docs/distributed.md)
  ray_address: null          # ray backend: a running cluster ("auto", "ray://head:10001"); null starts a local one
  ray_num_cpus: null         # ray backend, local cluster only: CPUs it may use (null: all)
replay_buffer:
  size: 1000000
  batch_size: 64             # transitions per update (DDPG paper), as slices of sequence_length steps
  sequence_length: 8         # actors run over each slice from its stored recurrent state (BPTT)
  burn_in: 2                 # first steps of a slice only refresh the stored state (no actor loss)
optim:                       # DDPG paper: actor 1e-4, critic 1e-3 with weight decay 1e-2, tau 1e-3; with those
  actor_lr: 1.0e-5           # the critic stays flat in the action over thousands of updates and Adam turns its
  critic_lr: 1.0e-3          # vanishing gradient into full steps: every actor is driven to its command bounds
  critic_weight_decay: 0.0   # (docs/hier_ddpg.md, "Why fine-tuning collapsed")
  updates_per_frame: 1.0     # gradient steps per collected frame
  actor_warmup_updates: 500  # critic-only updates first, so an initialised actor is not moved by a random critic
  freeze_high_level: false   # true: DDPG moves pi only; eta (its codes, its termination) stays as initialised
  grad_clip: 10.0
loss:
  gamma: 0.99
  tau: 0.005                 # SoftUpdate: target <- (1 - tau) target + tau online (DDPG paper 0.001)
  loss_function: l2
exploration:                 # Ornstein-Uhlenbeck on the env command (DDPG paper: theta 0.15, sigma 0.2)
  theta: 0.15
  sigma: 0.2
  dt: 1.0
  eps_init: 1.0              # noise scale, annealed linearly to eps_end over annealing_frames
  eps_end: 1.0
  annealing_frames: 1000000
ddpgfd:                      # DDPG from demonstrations (Vecerik et al. 2017), the same for every method that has
  demos: 20                  # demonstrations (a checkpoint's or data.path; without any: plain DDPG); train=paper:
  demo_fraction: 0.25        # all off, the paper's plain DDPG. demos: train-split demos of the recorder file
  critic_pretrain_updates: 1000 # replayed into a demo buffer kept all run; demo_fraction: share of each update's
  bc_weight: 1.0             # batch drawn from it; critic_pretrain_updates: critic-only steps on the demos'
  bc_anneal_updates: 4500    # discounted returns before collection; bc_weight: weight of a BC term (command MSE
                             # on the demo slices) at the first actor update, linearly to 0 over bc_anneal_updates
  q_filter: false            # true: BC only where the critic values the expert's command above the actor's (Nair 2018)
  q_alpha: null              # a: the actor's -Q term as -a Q / mean|Q| (TD3+BC, Fujimoto & Gu 2021: a = 2.5); null: -Q
  anchor_weight: 100.0       # w: + w/2 |theta - theta_0|^2 on the actor, theta_0 its imitation weights (L2-SP); only
                             # for actors initialised from demos (tvi, flat_il): a random theta_0 is nothing to keep
bc:                          # behaviour cloning (flat_il; hrl_init's low level; tvi's skill pi)
  updates: 1000
  batch_size: 16
  lr: 1.0e-3
  lr_schedule: constant      # constant | cosine: lr decays to 0 over bc.updates (tvirl.rl.behaviour_clone)
  window: null               # null: whole demonstrations from a zero state; k: random k-step windows (BC-RNN)
  input_noise: 0.0           # Gaussian noise on the BC inputs, in units of each input's std
  gripper_targets: 0.1       # gripper BC target = direction of its last change above 0.1 std (0: the raw change)
  labels: auto               # expert: the expert's commands as state differences (files of recipes/collect_demos.py,
                             # DART-style with noise=...); realised: the demos' state differences; auto: expert
                             # where the demos hold the expert's commands, else realised
eval:
  episodes: 50               # paper: 100
  every_frames: 2500
  seed: 10000                # episode i starts from seed + i (the same states for every method)
checkpoint_every_frames: 2500
seed: 0
device: auto
threads: null
resume: false                # continue run_dir from its last state (replay buffer, step count, optimisers)
run_dir: outputs/hier_ddpg/${env.task}/${method}/seed${seed}
hydra:
  run:
    dir: ${run_dir}
  output_subdir: null
  job:
    chdir: false
