# @package _global_
# The memory arm: the settings that learned ShellGameTouch-v1's memory from each of 3 seeds
# soonest (docs/findings.md), at the CPU benchmark's 64 frames a step and its steps.
# Departures from the paper's uniform loss: 16 windows of 4 frames a step, each window with a
# decision frame also holding its episode's first frame (the cue), so a step holds 16
# decisions where 4 windows of 16 hold 4; diffusion noise drawn toward high; a bank of 4
# whose writes keep their gradient within the window; and two training-only heads on the
# tokens' mean, standardised: one regresses each frame's chunk, one (weighted 4x) the coming
# decision's chunk.
sampler: group
batch: 16
window: 4
steps: 2500
lr: 5e-4
warmup: 100
decision_windows: true
noise_bias: all
policy:
  memory: {length: 4, backprop_writes: true}
  action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 4.0, readout_norm: true}
