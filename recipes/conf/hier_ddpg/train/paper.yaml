# @package _global_
# The paper's fine-tuning (Shankar & Gupta 2020, Sec. 5.3): plain DDPG from the TVI policies, 8-layer LSTMs,
# eta -> pi drawing each option as its planned joint path. These were the recipe's defaults until 2026-12-24;
# imitation-initialised actors lose what they had within 2,500 env steps under them (docs/hier_ddpg.md).
model:
  num_layers: 8
tvi_actor:
  low_level: plan
collector:
  total_frames: 100000
  warmup_frames: 2000
optim:
  actor_warmup_updates: 1000
ddpgfd:
  demos: 0
  critic_pretrain_updates: 0
  bc_weight: 0.0
  bc_anneal_updates: 10000
  anchor_weight: 0.0
bc:
  updates: 2000
eval:
  episodes: 10
  every_frames: 10000
checkpoint_every_frames: 10000
