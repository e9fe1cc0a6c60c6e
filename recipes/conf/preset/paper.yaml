# @package _global_
# The paper's setting (Shankar & Gupta 2020, Sec. 4 and its appendix): b sampled from q and
# trained by REINFORCE, 8-layer LSTMs of 128 units, z of 64, beta 0.01, the option-likelihood
# weight 0.01 then 1, epsilon 0.3 -> 0.05 over 30 epochs, Adam 1e-4, pi pretrained as a segment VAE.
model:
  estimator: reinforce
  hidden_size: 128
  num_layers: 8
  z_dim: 64
  option_length: null        # TVIModelConfig's [10, 26] (the paper gives no bounds)
loss:
  kl_weight: 0.01
  option_cost: 0.0
optim:
  lr: 1.0e-4
train:
  pretrain_epochs: 5
  joint_epochs: 30
  min_updates: 0
  max_minutes: 27
