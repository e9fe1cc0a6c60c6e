# The default schedule: fits in about 30 minutes on a 2-core CPU for the synthetic benchmark.
pretrain_epochs: 10          # pi as a segment VAE first
joint_epochs: 40             # then q, pi and eta jointly with the TVI objective
batches_per_epoch: null       # cap on updates per epoch (null: the whole split)
batch_size: 32
max_length: ${data.max_length}
checkpoint_every: 1          # epochs
log_every: 10                # updates
max_minutes: null            # stop training (then evaluate) after this wall-clock budget
