# @package _global_
# The authors' code's setting (CausalSkillLearning, as measured in shared/DESIGN.md), as far as
# tvirl's REINFORCE estimator expresses it: options of 12 to 16 steps, b's REINFORCE reward per
# step and immediate, eta detached from q's objective (only behaviour-cloned on q's samples), pi
# pretrained on random 12-16-step segments, 8x128 LSTMs, Adam 1e-4. Not reproduced (docs/method.md):
# the termination logits scaled by 0.01 plus fixed biases, pi frozen in joint training, batch 1.
model:
  estimator: reinforce
  hidden_size: 128
  num_layers: 8
  z_dim: 64
  option_length: [12, 16]
loss:
  kl_weight: 0.01
  option_cost: 0.0
  credit: immediate
  detach_high_level: true
optim:
  lr: 1.0e-4
train:
  pretrain_epochs: 5
  joint_epochs: 30
  min_updates: 0
  max_minutes: 27
