# The synthetic ground-truth skills benchmark (the default data of every recipe).
source: synthetic          # reader name in tvirl.data.sources
name: synthetic            # stored under <root>/<name>
root: null                 # default: $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets
path: null                 # file/folder for file-based sources
params:                    # passed to the reader
  num_trajectories: 2000
  state_dim: 8
  skills_per_trajectory: [3, 5]
  skill_duration: [12, 24]
  observation_noise: 0.0
  seed: 0
preprocessing:             # applied in order; recorded in the dataset metadata
  - {name: normalize}
  - {name: state_difference_actions}
split: {test_fraction: 0.1, seed: 0}
max_length: 100            # window for model.option_length=auto (half of min(mean demo, this)); train=smoke cuts batches to it
rebuild: false             # true: rebuild the stored dataset (atomically) if it differs
