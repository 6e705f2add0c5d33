# @package _global_
# One GPU: a larger model (the reference's small DiT: 6 blocks of width 384), a larger
# batch and longer training, bf16 autocast and torch.compile.
batch: 32
window: 16
steps: 20000
lr: 3e-4
warmup: 500
checkpoint_every: 1000
eval_every: 5000
eval_episodes: 20
bf16: true
compile: true
device: cuda
policy:
  vision: {dino_width: 128, siglip_width: 128, depth: 4}
  perception: {hidden: 256, width: 128}
  cognition: {width: 256, depth: 4}
  action: {width: 384, depth: 6}
