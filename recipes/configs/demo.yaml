# The ten-minute demonstration: python recipes/demo.py (make demo)
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

task: ShellGameTouch
demo_episodes: 200        # scripted demos (held-out seeds are tested)
image_size: 32
eval_episodes: 50         # per method, the same held-out seeds
eval_envs: 10
jobs: 2                   # the two policies trained side by side, one core each
out_dir: outputs/demo
train:                    # TrainConfig fields (both methods)
  steps: 600               # what fits ten minutes on 2 cores with both policies training
  batch: 4
  window: 16               # a window holds the cue and the decision, 9-13 frames later
  lr: 5e-4
  warmup: 100
  checkpoint_every: 250
  augment: {enabled: false}
  overrides: {action: {chunk: 8}}   # the memory task's episodes are 15-30 steps long

hydra:
  run:
    dir: .
  output_subdir: null
