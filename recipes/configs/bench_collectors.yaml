# Collector throughput, 1 vs 2 worker processes: python recipes/bench_collectors.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

task: ShellGameTouch
num_envs: 16            # scenes (8 scenes x 8 steps per batch gave 1.52x for the expert, 16 x 16 1.93x)
batch_steps: 16         # steps of every scene per collected batch
workers: [1, 2]
expert_frames: 8000
policy_frames: 1600
out: results/bench_collectors.json

hydra:
  run:
    dir: .
  output_subdir: null
