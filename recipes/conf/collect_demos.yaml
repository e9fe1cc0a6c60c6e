# python recipes/collect_demos.py task=<Task> num_demos=N out=<path.hdf5> [num_workers=2] [seed=0]
defaults:
  - override hydra/job_logging: stdout   # no .log file next to the output
  - _self_

task: Lift                 # Lift, PickPlace{Bread,Can,Cereal,Milk}, NutAssembly{Round,Square}
robot: Sawyer
num_demos: 10              # successful episodes to keep
out: ???                   # output .hdf5 (robomimic layout + skill_id / task)
overwrite: false           # true: replace an existing file (still written atomically)
seed: 0                    # episode i uses seed + i; failures are skipped, not retried
num_workers: 1             # processes, one env each
max_attempts: null         # default 2 * num_demos + 10
progress: true
noise: 0.0                 # >0: DART-style collection, N(0, noise^2) added to each executed arm command;
                           # the expert's clean commands are stored as expert_actions (the BC label)
env:                       # RobosuiteEnv options
  max_steps: 500           # a timeout truncates (and the episode counts as failed)
  reward_shaping: true
  max_joint_velocity: 1.0  # rad/s at action 1
  control_freq: 20
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
