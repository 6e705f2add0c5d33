# The demonstration of memory at work (about 10 minutes on 2 cores): python recipes/demo.py (make demo)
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
  steps: 1250              # the memory emerges after about 1,000 steps (benchmark table shell)
  batch: 4
  window: 16               # a window holds the cue and the decision, 9-13 frames later
  lr: 5e-4
  warmup: 100
  checkpoint_every: 250
  augment: {enabled: false}
  # the memory arm (benchmark table shell; departures from the paper's recipe, docs/findings.md):
  # windows with a decision hold the cue, diffusion noise toward high, a bank of 4 whose writes
  # keep their gradient, and two training-only heads on the tokens' mean, standardised: one
  # regresses each frame's chunk, one (weighted 4x) the coming decision's chunk; a third
  # regresses the episode's first frame from every later one (recall: the retrieval is asked
  # for the cue from the start); one noise draw per window (half the step's time, some of its
  # learning). The reactive policy gets the same (its memory fields unused). Both see through
  # convolutional stems (vision.stem=conv). Stems and recall validated higher than without
  # at this budget (docs/findings.md)
  decision_windows: true
  noise_bias: all
  overrides:
    action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 4.0, readout_norm: true, repeat: 1, recall_weight: 1.0}
    memory: {length: 4, backprop_writes: true}
    vision: {stem: conv}

hydra:
  run:
    dir: .
  output_subdir: null
