# A frame stack's training step, distinct frames vs every frame: python recipes/bench_train_step.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

policy: framestack8
image_size: 32         # the CPU benchmark's
batch: 8               # the CPU benchmark's 8 rows of 8 frames
window: 8
episodes: 100
episode_lengths: [6, 16]   # the memory tasks' demo episodes
tasks: [ShellGameTouch, RememberColor3]   # whose instructions the episodes get (the main table's)
overrides: {action: {chunk: 8}}
steps: 3               # timed steps per round
repeats: 5             # alternating rounds; the median is reported
threads: 2
compile: false         # true: a torch.compile'd copy of the current step too (minutes to compile)
out: results/bench_train_step.json

hydra:
  run:
    dir: .
  output_subdir: null
