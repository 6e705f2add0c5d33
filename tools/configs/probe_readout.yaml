# How readily is the cue read from the cue frame's tokens? python tools/probe_readout.py checkpoint=... dataset=...
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

checkpoint: ???            # a trained policy (its tokens of each episode's first frame)
dataset: ???               # demos of a memory task (episodes that hold before their first move)
lateral_dim: 0             # the action dimension the cue decides
train_fraction: 0.8        # of the episodes, fitted on; the rest scored
batches: [4, 16, 64]       # rows a head step (4: the windows of the CPU preset's training step)
steps: 1250
lr: 5e-4                   # the CPU preset's
episodes_at_once: 50
seed: 0
out: outputs/probe_readout.json

hydra:
  run:
    dir: .
  output_subdir: null
