# robomimic hdf5 (e.g. low_dim.hdf5): state = the chosen obs keys; the file's mask/train and
# mask/valid filters are the split when present (split below is used only without them).
source: robomimic          # reader name in tvirl.data.sources
name: null                 # stored under <root>/<name>; null: <source>-<file stem>-<path hash>
root: null                 # default: $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets
path: ???                  # the robomimic .hdf5 file
params:                    # passed to the reader
  strict: true             # false: skip bad demos with a warning (listed in the metadata)
  obs_keys: [robot0_joint_pos, robot0_gripper_qpos]   # 7 joints + 2 finger positions
  context_keys: [robot0_eef_pos, robot0_eef_quat, object]
  use_actions: true        # keep the recorded actions (state_difference_actions replaces them)
  filter_key: null         # read only the demos of mask/<filter_key>
  train_filter: train
  test_filter: valid
preprocessing:             # applied in order; recorded in the dataset metadata
  - {name: command_events}   # where the recorded gripper command (last action dim) switches: option starts
  - {name: rescale_gripper, dims: [7, 8]}   # the two finger positions -> [-1, 1]
  - {name: normalize}
  - {name: state_difference_actions}
split: {test_fraction: 0.1, seed: 0}
max_length: 100            # window for model.option_length=auto (half of min(mean demo, this)); train=smoke cuts batches to it
rebuild: false             # true: rebuild the stored dataset (atomically) if it differs
