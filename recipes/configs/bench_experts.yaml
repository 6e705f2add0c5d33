# Scripted-expert success per task: python recipes/bench_experts.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

tasks: all
episodes: 200
seed: 10000        # layout seeds episode_seed(seed, task, i): disjoint from demo collection (seed 0)
batch: 25          # scenes stepped together
out: results/bench_experts.json

hydra:
  run:
    dir: .
  output_subdir: null
