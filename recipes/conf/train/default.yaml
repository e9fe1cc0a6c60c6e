# The default schedule; max_minutes keeps the whole run within about 30 minutes on a 2-core CPU.
pretrain_epochs: 5           # pi as a segment VAE first
joint_epochs: 30             # then q, pi and eta jointly with the TVI objective
batches_per_epoch: null       # cap on updates per epoch (null: the whole split)
batch_size: 32
max_length: ${data.max_length}
checkpoint_every: 1          # epochs
log_every: 10                # updates
max_minutes: 27              # stop training (checkpoint, then evaluate) after this wall-clock budget
