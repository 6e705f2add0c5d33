# Does a policy fit its demos? python recipes/diagnose_fit.py dataset=... [checkpoint=...]
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

dataset: data/demo
policy: reactive           # the preset of the fit probe (see train_imitation.py)
overrides: {action: {chunk: 8}}
frames: 64                 # fixed dataset frames the probe trains on (0 steps: skip the probe)
steps: 400
batch: 32
lr: 5e-4
eval_every: 100
checkpoint: null           # a trained policy to play on its own training layouts
task: ShellGameTouch
episodes: 20               # training layouts played, one episode each
max_steps: 30
seed: 0
out: results/diagnose_fit.json

hydra:
  run:
    dir: .
  output_subdir: null
