# @package _global_
# The paper's training recipe, with none of this project's departures: MemoryVLA's model
# (policy=memoryvla: a bank of 16 that merges, detached writes, the gate, chunks of 16,
# CFG 1.5, DDIM 10), its optimisation (lr 2e-5 constant without warm-up, no weight decay,
# grad-norm clip 1.0, bf16, a global batch of 256: 16 groups of 16 frames), the paper's
# frame augmentation drawn per frame, a uniform loss over frames and diffusion timesteps,
# and CogACT's adaptive ensemble of K = 2 chunks at execution. The paper gives no step
# count and no EMA: the steps are the default's, EMA off. The CPU defaults depart from it
# where docs/findings.md measured why (augmentation off, each step's own chunk).
sampler: group
batch: 16
window: 16
lr: 2e-5
schedule: constant
warmup: 0
weight_decay: 0.0
grad_clip: 1.0
ema: 0.0
bf16: true
keyframe_weight: 0.0
decision_windows: false
decision_weight: 1.0
noise_bias: none
augment: {enabled: true, per: frame}
policy:
  cognition: {layout: visual_first, tokenizer: bytes}
  memory: {length: 16, consolidation: merge, backprop_writes: false, fusion: gate, write: fused}
  action: {chunk: 16, cfg_scale: 1.5, inference_steps: 10, repeat: 4, aux_weight: 0.0}
  execution: {ensemble_chunks: 2}
