# @package _global_
# The whole pipeline in well under 2 minutes on a 2-core CPU: tiny networks, few updates.
train:
  pretrain_epochs: 1
  joint_epochs: 2
  min_updates: 0
  batches_per_epoch: 4       # cap on updates per epoch (null: the whole split)
  batch_size: 16
  max_length: ${data.max_length}
  checkpoint_every: 1
  log_every: 2
  max_minutes: null
model:
  hidden_size: 32
  num_layers: 1
  z_dim: 8
eval:
  num_plot: 2
  max_trajectories: 32
  max_embedding_points: 500
