# Files of tvirl's scripted-expert recorder (robomimic layout + per-step skill_id and a task
# attr): state = obs/joint_pos (7) + obs/gripper (1), the gripper already in [-1, 1] as the
# env reports it (no rescale_gripper, so skills learned offline see the online state layout).
source: robosuite          # reader name in tvirl.data.sources
name: null                 # stored under <root>/<name>; null: <source>-<file stem>-<path hash>
root: null                 # default: $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets
path: ???                  # the recorded .hdf5 file
params:                    # passed to the reader
  strict: true             # false: skip bad demos with a warning (listed in the metadata)
  obs_keys: [joint_pos, gripper]
  context_keys: [robot_state, object_state]   # used where present
  use_actions: true
  filter_key: null
  train_filter: train
  test_filter: valid
preprocessing:             # applied in order; recorded in the dataset metadata
  - {name: command_events}   # where the recorded gripper command (last action dim) switches: option starts
  - {name: normalize}
  - {name: state_difference_actions}
split: {test_fraction: 0.1, seed: 0}
max_length: 100            # window for model.option_length=auto (half of min(mean demo, this)); train=smoke cuts batches to it
rebuild: false             # true: rebuild the stored dataset (atomically) if it differs
