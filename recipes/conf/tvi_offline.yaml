# python recipes/tvi_offline.py [data=<name>] [train=smoke] [key=value ...]
defaults:
  - _self_                   # first, so that data/train groups (train=smoke) can override it
  - data: synthetic
  - train: default

model:                       # tvirl.modules.TVIModelConfig; null = its default (the one place defaults live)
  hidden_size: null          # default 128 (paper: 8-layer LSTMs, 128 hidden units, z of 64 dims)
  num_layers: null           # default 8
  z_dim: null                # default 64
  min_scale: null            # floor of the softplus scales of pi, q and eta (default 1e-3)
  low_level_prev_action: null  # feed a_{t-1} to pi (default true, the paper's); false makes pi lean on z
  low_level_memoryless: null   # true: pi(a_t | s_t, z_t) without history (z must carry the motion)
  low_level_phase: null      # true: pi also reads the option phase (steps since the option began)
  low_level_scale: null      # a fixed action scale for pi (null: learned, softplus + min_scale)
  option_length: null        # [min, max] option length in stored steps (default [10, 26]); a data config may set its own
  estimator: null            # gradient estimator of q's terminations (default reinforce)
loss:
  kl_weight: 0.01            # weight of the -log q term (beta-VAE style)
  option_weight: [0.01, 1.0] # option-likelihood (eta) weight: early, then after warm-up
  option_warmup_epochs: 5
  pretrain_kl_weight: 0.01
  pretrain_on_stored_boundaries: false  # diagnostic only: pretrain pi on the stored ("skill", "boundary")
                             # segments (ground truth on synthetic data: an oracle, not a benchmark setting)
  num_samples: 1             # segmentations sampled per trajectory (K > 1 costs K x per update)
  baseline: running          # REINFORCE baseline: running | learned | leave_one_out (needs num_samples > 1)
  credit: reward_to_go       # b_t scored by the return from t on (or: trajectory)
  option_cost: 0.0           # nats per option start charged to the REINFORCE return (a duration prior)
autocast: null               # bf16: LSTMs under bfloat16 autocast (about 2x faster on AMX CPUs / GPUs)
exploration:                 # epsilon-greedy on b, epsilon-scaled z noise, linear decay
  start: 0.3
  end: 0.05
  epochs: 30
optim:
  lr: 1.0e-4
  grad_clip: 10.0
logger:
  backend: csv               # csv | tensorboard | wandb
  project: tvirl
eval:
  num_plot: 4                # trajectories in the reconstruction overlay
  max_trajectories: null     # cap on held-out trajectories scored (null: all)
  max_embedding_points: 2000
seed: 0
device: auto                 # auto: CUDA when present
threads: null                # torch.set_num_threads; null leaves torch's default
resume: false                # continue the run in run_dir from its last checkpoint
checkpoint: null             # evaluate this checkpoint (file or run dir) instead of training
run_dir: outputs/tvi_offline/${now:%Y-%m-%d_%H-%M-%S}
hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false
