# python recipes/tvi_offline.py [data=<name>] [preset=amortised|paper|csl] [train=smoke] [key=value ...]
# The defaults are the exact segmental estimator with movement primitives (docs/method.md);
# preset=amortised is its amortised option model, preset=paper the paper's REINFORCE setting,
# preset=csl the authors' code's.
defaults:
  - _self_                   # first, so that the groups below can override it
  - data: synthetic
  - preset: null             # conf/preset/<name>.yaml: amortised | paper | csl
  - train: default           # last: train=smoke shrinks whatever the preset chose

model:                       # tvirl.modules.TVIModelConfig; null = its default (the one place defaults live);
                             # a value set here is the recipe's own default (option_length, action_units: from the data)
  estimator: null            # exact (default): option boundaries marginalised by a semi-Markov DP;
                             # reinforce: b sampled from q, REINFORCE (the paper's; preset=paper)
  hidden_size: null          # LSTM units of q (and eta) (default 64; paper: 128)
  num_layers: null           # default 1 (paper: 8)
  z_dim: null                # default 16 (paper: 64)
  min_scale: null            # floor of the softplus scales of q and eta (and the reinforce pi) (default 1e-3)
  option_length: auto        # [min, max] option length in stored steps; auto: from the data (at most half a mean
                             # demonstration, 1/8 of that at least); null: TVIModelConfig's [10, 26]; a data
                             # config may set its own
  # exact estimator only (beta and the option cost are loss.kl_weight and loss.option_cost)
  action_units: per_dim      # per_dim: each dim scored in units of its own training std (a gripper dim that moves 5x
                             # more no longer drowns the arm); shared: one noise scale for every action dim
  segment_model: null        # primitives (default): pi a mixture of linear-Gaussian movement primitives, every
                             # option's evidence exact; amortised (preset=amortised): a span encoder q(z | option) + basis decoder
  num_primitives: null       # primitives: the number of primitive types (default 8)
  primitive_dim: null        # primitives: each type's parameter dims (default: the action dims)
  basis_degree: null         # pi: Legendre polynomials in the option's phase per action dim (default 6)
  basis_harmonics: null      # primitives: periodic paths per action dim, 1..m cycles per option (default 0)
  option_code: null          # primitives: eta's target per option, type (one-hot type | parameters | length, default)
                             # or path (the path's basis weights | length: one target per motion, whatever its type)
  amplitude_scale: null      # primitives: each option scales its type's mean motion by alpha ~ N(1, tau^2), summed out
                             # exactly, tau learned per type from this start (default 0: alpha = 1, off)
  fit_features: null         # amortised: q also reads each candidate's least-squares fit in that basis (default false)
  learn_durations: null      # learn the duration prior p(L) (default false: uniform over the allowed lengths)
  command_events: null       # where the data records command events (its gripper's open/close switches, preprocessing
                             # command_events), each starts an option (default true; data without them is unaffected)
  high_level_hidden_size: null  # eta's LSTM (default: hidden_size / num_layers)
  high_level_num_layers: null
  # reinforce estimator only (pi is a causal LSTM over (s, a_{t-1}, z))
  low_level_prev_action: null  # feed a_{t-1} to pi (default true, the paper's); false makes pi lean on z
  low_level_memoryless: null   # true: pi(a_t | s_t, z_t) without history (z must carry the motion)
  low_level_phase: null      # true: pi also reads the option phase (steps since the option began)
  low_level_scale: null      # a fixed action scale for pi (null: learned, softplus + min_scale)
loss:
  kl_weight: 1.0             # beta on KL(q(z | option) || N(0, I)): 1 pays each option's code in full
  option_cost: 0.0           # extra nats per option (exact: in every option's score; reinforce: in the return)
  # exact estimator: deterministic annealing - the posterior over segmentations is flattened by a temperature T
  # (the objective T log sum exp(score / T)), T annealed linearly to 1, so no segmentation is locked in early
  temperature: 10.0          # T at the start (1: off)
  temperature_until: 0.6     # ... reaching 1 after this fraction of the joint epochs
  # exact estimator with primitives only: every option's gradient is shared among the primitive types as
  # (1 - eps) * posterior + eps / K (the value stays exact), eps annealed linearly to 0, so no type dies early
  type_mixing: 0.5           # eps at the start (0: off)
  type_mixing_until: 0.3     # ... reaching 0 after this fraction of the joint epochs
  # exact estimator: a length curriculum - the longest option allowed grows linearly from length_start x the
  # shortest to the longest, so the model learns short motions before it may blur them into long options
  length_start: 2.0          # null: off (every length from the start)
  length_until: 0.3          # ... reaching the longest after this fraction of the joint epochs
  # exact estimator with primitives only: a type whose prior falls below 1/(4K) takes half of the heaviest type - the
  # two keep its mean motion and divide its span's singular directions, then compete for its skills - every epoch in
  # these fractions of the joint epochs; each type is refilled once at most
  type_splitting: [0.3, 0.6]  # null: off
  type_split_threshold: 0.25 # a type is dead below this / K of the prior (or of the options)
  type_split_on: prior       # prior: softmax(type_logits) | options: its share of q's MAP options on the first 128
                             # training trajectories (splits more: synthetic better, Lift worse, docs/method.md)
  type_split_noise: 0.1      # the halves' opposite perturbations of their spans, relative to the span's RMS
  # exact estimator with primitives only: merge moves over these fractions of the joint epochs (about 10 probes) -
  # the type with most pairs of consecutive MAP options on the probe gives their joined segments to a dead type,
  # kept only if the probe's log Z rises and q's options then draw it (docs/method.md)
  type_merging: [0.6, 1.0]   # null: off
  # exact estimator with primitives only: cut moves over these fractions of the joint epochs (the same probes) - the
  # type with most MAP options that pause inside has each cut at the pause where two pieces fit it best, dead types
  # fitted to the heads and the tails; kept on the merge move's test (docs/method.md, "Cut moves")
  type_cutting: [0.6, 1.0]   # null: off
  # reinforce estimator only
  option_weight: [0.01, 1.0] # option-likelihood (eta) weight: early, then after warm-up
  option_warmup_epochs: 5
  pretrain_kl_weight: 0.01
  pretrain_on_stored_boundaries: false  # diagnostic only: pretrain pi on the stored ("skill", "boundary")
                             # segments (ground truth on synthetic data: an oracle, not a benchmark setting)
  num_samples: 1             # segmentations sampled per trajectory (K > 1 costs K x per update)
  baseline: running          # REINFORCE baseline: running | learned | leave_one_out (needs num_samples > 1)
  credit: reward_to_go       # b_t scored by the return from t on (or: trajectory | immediate)
  detach_high_level: false   # true: eta only behaviour-clones q's samples (the authors' code)
train:                       # the schedule (train/<name>.yaml adds batch sizes and logging)
  pretrain_epochs: 5         # reinforce: pi as a segment VAE first (the exact estimator needs none)
  joint_epochs: 30           # then q, pi and eta jointly ...
  min_updates: 1500          # ... for at least this many updates (more epochs on a small dataset)
  max_minutes: 12            # stop training (checkpoint, then evaluate) after this wall-clock budget
autocast: null               # bf16: LSTMs under bfloat16 autocast (about 2x faster on AMX CPUs / GPUs)
exploration:                 # reinforce only: epsilon-greedy on b, epsilon-scaled z noise, linear decay
  start: 0.3
  end: 0.05
  epochs: 30
optim:
  lr: 3.0e-3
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
