# MIME (Baxter): <task>/<demo>/joint_angles.txt + left_gripper.txt + right_gripper.txt.
# State (16): 7 left-arm joints, 7 right-arm joints, left gripper, right gripper.
source: mime               # reader name in tvirl.data.sources
name: null                 # stored under <root>/<name>; null: <source>-<file stem>-<path hash>
root: null                 # default: $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets
path: ???                  # the MIME root folder (or one task / demo folder)
params:                    # passed to the reader
  strict: true             # false: skip bad demos with a warning (listed in the metadata)
  truncate_to_shortest: false   # true: cut joint/gripper files of unequal length to the shortest
preprocessing:             # applied in order; recorded in the dataset metadata
  - {name: downsample, factor: 20}   # x20 in time as in the paper
  - {name: rescale_gripper, dims: [14, 15]}
  - {name: normalize}
  - {name: state_difference_actions}
split: {test_fraction: 0.1, seed: 0}
max_length: 100            # window for model.option_length=auto (half of min(mean demo, this)); train=smoke cuts batches to it
rebuild: false             # true: rebuild the stored dataset (atomically) if it differs
