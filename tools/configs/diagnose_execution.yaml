# What the action ensemble does to trained policies, on validation seeds: python tools/diagnose_execution.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

runs:                      # run directories (their best/ checkpoint, else final/)
  - runs/benchmark/cpu/main_5000/memoryvla_5000
  - runs/benchmark/cpu/main_5000/reactive_5000
demos: runs/benchmark/cpu/demos_main_32px   # the runs' demos: their seeds are never played (null: none)
tasks: [ShellGameTouch, RememberColor3]
candidates:                # config overrides that keep the weights; {}: the checkpoint's own (K = 2, alpha 0.1)
  - {}
  - {execution: {ensemble_alpha: 1.0}}
  - {execution: {ensemble_alpha: 10.0}}    # a chunk that disagrees with the newest weighs ~e^-10 of it
  - {execution: {ensemble_chunks: 1}}      # each step's own chunk
episodes: 50               # validation episodes per task and candidate
num_envs: 10
out: outputs/diagnose_execution.json

hydra:
  run:
    dir: .
  output_subdir: null
