# Motion capture: a folder of CMU .asf/.amc (or .bvh) files, an .asf (its .amc files), an .amc
# or a .bvh. State: root-relative joint positions in metres (22 body joints = 66 dims by default).
source: mocap              # reader name in tvirl.data.sources
name: null                 # stored under <root>/<name>; null: <source>-<file stem>-<path hash>
root: null                 # default: $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets
path: ???                  # folder or file
params:                    # passed to the reader
  strict: true             # false: skip bad files with a warning (listed in the metadata)
  all_joints: false        # true: every bone (CMU: 30) / every joint and End Site (BVH)
  joints: null             # or an explicit list of joint names
  asf: null                # the skeleton of .amc files when it cannot be found by subject number
  remove_root_rotation: false   # true: positions in the root's frame (heading removed)
  amc_frame_rate_hz: 120.0 # CMU's capture rate (AMC files do not store it)
  bvh_metres_per_unit: 0.01     # BVH offsets in centimetres
  clip_frames: null        # N: cut each trial into consecutive clips of N frames (remainder joins the last)
  min_trajectories: 10     # clip_frames null and fewer trials than this: clips of (total frames / this) ...
  min_clip_frames: 240     # ... frames, but at least this many (2 s at 120 Hz)
preprocessing:             # applied in order; recorded in the dataset metadata
  - {name: downsample, factor: 20}   # 120 Hz -> 6 Hz, x20 as in the paper
  - {name: normalize}
  - {name: state_difference_actions}
split: {test_fraction: 0.1, seed: 0}
max_length: 100            # window for model.option_length=auto (half of min(mean demo, this)); train=smoke cuts batches to it
rebuild: false             # true: rebuild the stored dataset (atomically) if it differs
