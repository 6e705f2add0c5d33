# Does a policy learn where the named cube is? python tools/diagnose_grounding.py dataset=DEMOS
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

dataset: data/demo         # PickPlace demos
preset: reactive           # the policy's preset (see train_imitation.py)
overrides: {action: {chunk: 8}}
colour: null               # only the episodes that name this colour (null: all)
frames: 4                  # first frames of each training episode trained on
held_out: 100              # the last episodes, scored at their first frame
steps: 1200
batch: 32                  # single frames a step
lr: 5e-4
eval_every: 200
seed: 0
out: outputs/diagnose_grounding.json

hydra:
  run:
    dir: .
  output_subdir: null
