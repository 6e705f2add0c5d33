# Training and inference cost against the floor: python recipes/bench_cost.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

threads: 2               # the training step's (and the default elsewhere)
call_threads: [1, 2]     # policy calls are timed at each; the record keeps the faster per batch size
repeats: 5               # alternating rounds; the median round is reported
calls: 10                # policy calls per round and variant
image_size: 64           # policy calls: the default config's
batches: [1, 8]
train:                   # the training step: the CPU benchmark's settings
  image_size: 32
  chunk: 8
  batch: 8               # windows
  window: 8              # frames per window
  episodes: 100
  episode_lengths: [6, 16]
  tasks: [ShellGameTouch, RememberColor3]   # whose instructions the episodes get
  steps: 2               # training steps per round and variant
out: results/bench_cost.json

hydra:
  run:
    dir: .
  output_subdir: null
