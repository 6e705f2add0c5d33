# How many layouts the colour match takes, with the cue frame given: python tools/diagnose_matching.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

task: RememberColor3
image_size: 32             # the CPU benchmark's
sizes: [250, 500, 1000, 2000, 5000]   # training layouts (each a fresh classifier)
test_episodes: 1000
updates: [400, 1000, 2000]   # optimiser steps (each a fresh classifier)
batch: 64
lr: 1e-3
weight_decay: 0.05
without_cue: true          # the largest size and updates again with the cue frame blanked
net: cnn                   # cnn | vit_patch | vit_conv (the policy's ViT with that vision.stem) | memory
policy: {}                 # net=memory: PolicyConfig fields, e.g. {vision: {stem: conv}, memory: {key_init: query}}
loss: ce                   # ce: classify the slot | mse: regress its place (slots evenly over [-1, 1])
readout: attention         # net=memory: attention (a learned query, as the DiT) | mean (the heads') | flat
seed: 0
out: outputs/diagnose_matching.json

hydra:
  run:
    dir: .
  output_subdir: null
