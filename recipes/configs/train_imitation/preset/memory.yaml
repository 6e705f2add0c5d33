# @package _global_
# The memory arm: the settings that learned ShellGameTouch-v1's memory from each of 3 seeds
# (97%, 93%, 95%; benchmark table shell, memoryvla_dense16_length4_foresight4_mean_norm_seed*;
# docs/findings.md), at the CPU benchmark's rate and steps. Departures from the paper's
# uniform loss: a window with a decision frame also holds its episode's first frame (the
# cue), diffusion noise drawn toward high, a bank of 4 whose writes keep their gradient
# within the window, and two training-only heads on the tokens' mean, standardised: one
# regresses each frame's chunk, one (weighted 4x) the coming decision's chunk.
sampler: group
window: 16
steps: 2500
lr: 5e-4
warmup: 100
decision_windows: true
noise_bias: all
policy:
  memory: {length: 4, backprop_writes: true}
  action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 4.0, readout_norm: true}
