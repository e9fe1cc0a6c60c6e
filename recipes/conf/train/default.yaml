# Batches and bookkeeping; the epochs and the time budget are set by tvi_offline.yaml or a preset.
batches_per_epoch: null       # cap on updates per epoch (null: the whole split)
batch_size: 32
max_length: null              # whole trajectories (or windows of at most this many steps): a window's first step
                              # is an option start, so windows that cut demos teach a boundary they do not have
checkpoint_every: 1          # epochs
log_every: 10                # updates
