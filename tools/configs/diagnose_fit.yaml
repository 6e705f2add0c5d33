# Does a policy fit its demos? python tools/diagnose_fit.py dataset=... [checkpoint=...]
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

dataset: data/demo
policy: reactive           # the preset of the fit probe (see train_imitation.py)
overrides: {action: {chunk: 8}}
frames: 64                 # fixed dataset frames the probe trains on
steps: 400                 # 0: skip the fit probe
batch: 32
lr: 5e-4
eval_every: 100
memory:                    # the memory probe on task's episodes (steps 0: skip)
  episodes: 1000           # trained on (at most), before the held-out ones
  held_out: 32             # the task's last episodes, where the decision error is measured
  steps: 0
  rows: 8                  # groups per batch
  window: 8                # frames per group
  keyframe_weight: 0
checkpoint: null           # a trained policy to play on its own training layouts
task: ShellGameTouch
episodes: 20               # training layouts played, one episode each
max_steps: 30
counterfactual: 0           # held-out layouts played once per hidden target (with checkpoint)
cue:                       # with checkpoint: linear read-outs of the cue from the first frame
  probe: false
  decision: false          # and of the cue and the target from the tokens at the decision frame
  train_fraction: 0.8      # of the task's demo episodes, fitted on; the rest scored
  weight_decay: 1e-3
seed: 0
out: outputs/diagnose_fit.json

hydra:
  run:
    dir: .
  output_subdir: null
