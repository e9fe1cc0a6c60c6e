# RoboTurk / robosuite demonstrations: demo.hdf5 (+ models/ for robosuite v0.1 files), or a
# folder of task files (the RoboTurk pilot's bins-*/pegs-*) -> one multi-task dataset.
# State: the arm joints + one gripper value (right - left finger, already mapped to [-1, 1] by
# the reader from the model's finger joint ranges, so no rescale_gripper here).
source: roboturk           # reader name in tvirl.data.sources
name: null                 # stored under <root>/<name>; null: <source>-<file stem>-<path hash>
root: null                 # default: $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets
path: ???                  # demo.hdf5 or a folder of task files
params:                    # passed to the reader
  strict: true             # false: skip bad demos with a warning (listed in the metadata)
  context: true            # gripper pose (MuJoCo kinematics) + object poses from the states
  arm_joints: null         # null: found from the MJCF (the joint chain leading to each gripper)
  gripper_joints: null     # null: the finger joints of each gripper
preprocessing:             # applied in order; recorded in the dataset metadata
  - {name: command_events, required: false}   # gripper_actuations' switches (files that record them): option starts
  - {name: downsample, factor: 20}   # ~90 Hz recordings, x20 in time as in the paper
  - {name: normalize}
  - {name: state_difference_actions}
split: {test_fraction: 0.1, seed: 0}
max_length: 100            # window for model.option_length=auto (half of min(mean demo, this)); train=smoke cuts batches to it
rebuild: false             # true: rebuild the stored dataset (atomically) if it differs
