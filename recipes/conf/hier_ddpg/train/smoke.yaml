# @package _global_
# The whole pipeline in well under 2 minutes on a CPU core: tiny networks, a few hundred env steps.
env:
  max_steps: 20
model:
  hidden_size: 16
  num_layers: 1
  z_dim: 4
  option_length: [3, 6]
critic:
  hidden_size: 32
  num_layers: 1
collector:
  total_frames: 80
  frames_per_batch: 40
  warmup_frames: 40
replay_buffer:
  size: 10000
  batch_size: 16
optim:
  updates_per_frame: 0.25
  actor_warmup_updates: 5
ddpgfd:
  demos: 2
  critic_pretrain_updates: 5
  bc_anneal_updates: 30
bc:
  updates: 10
  batch_size: 4
eval:
  episodes: 2
  every_frames: 40
checkpoint_every_frames: 40
