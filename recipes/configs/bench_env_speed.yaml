# Env steps per second with 64x64 pixels: python recipes/bench_env_speed.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

tasks: [ShellGameTouch, InterceptMedium, ConveyorPickMid]
image_size: 64
steps: 1500            # env steps per measurement (per scene for batched envs)
batch: 16              # scenes stepped in one process
workers: 2             # ParallelEnv workers
repeats: 3             # best of N, measured alternately so that noise hits all alike
collect_episodes: 64   # demo-collection frames/s with `workers` processes (start-up included)
dmc_tasks: [reacher-easy, point_mass-easy]
dmc_steps: 300         # env steps per dm-control measurement (one scene)
dmc_frame_skip: 2
dmc_macro: 8           # actions per macro action (MacroAction vs TorchRL's MultiAction)
out: results/bench_env_speed.json

hydra:
  run:
    dir: .
  output_subdir: null
