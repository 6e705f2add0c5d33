# Imitation training: python recipes/train_imitation.py datasets=[data/demos/...] policy=memoryvla
# Fields are mvla_rl.training.imitation.TrainConfig; the GPU preset: +preset=gpu
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

datasets: [data/demo]
policy: memoryvla          # reactive | memoryvla | memoryvla_pp | framestack4 | framestack8
overrides: {}              # nested PolicyConfig fields, from the command line: +overrides.memory.length=4
world_model: null          # MemoryVLA++: runs/world_model/checkpoint.pt
feature_cache: true        # MemoryVLA++ (frozen world model): precompute its features beside the dataset
sampler: group             # group (time-sorted frames of one episode) | stream (episodes in order)
batch: 4                   # rows: groups or streams
window: 16                 # frames per row
steps: 2000
keyframe_weight: 0         # up-weight frames where the expert action changes (keyframe-focused BC); 0: the paper's uniform loss
max_minutes: 0             # wall-clock budget (0: none)
lr: 3e-4
weight_decay: 0.01
warmup: 100
schedule: cosine           # cosine | constant
grad_clip: 1.0
ema: 0.995                 # 0: no EMA
augment:
  enabled: true
  crop_area: 0.9
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  hue: 0.05
bf16: true                 # on GPU
compile: false
parallel: ddp              # under torchrun: ddp | fsdp (FSDP2: parameters, gradients and optimiser state sharded over the ranks; needs ema > 0)
device: auto
seed: 0
checkpoint_every: 200
eval_every: 0
eval_episodes: 0           # validation episodes per task (validation seeds, not the test seeds)
eval_envs: 10
resume: true
out_dir: runs/imitation/${policy}
logger: csv                # csv | tensorboard (pip install "mvla_rl[tb]") | wandb (pip install "mvla_rl[wandb]")
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
