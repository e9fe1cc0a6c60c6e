# Batches and bookkeeping; the epochs and the time budget are set by tvi_offline.yaml or a preset.
batches_per_epoch: null       # cap on updates per epoch (null: the whole split)
batch_size: 32
max_length: ${data.max_length}
checkpoint_every: 1          # epochs
log_every: 10                # updates
