# Adapt the world model on demonstrations: python recipes/train_world_model.py dataset=data/demos/...
# Fields of mvla_rl.training.world_model.WorldModelTrainConfig.
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

dataset: data/demo
model:                  # mvla_rl.config.WorldModelConfig (a policy's imagination.world_model); image_size: the dataset's
  horizon: 4            # K imagined frames
  past_frames: 2        # frames before the current one it reads (0: the current frame alone)
  change_threshold: 0.2 # decoded change at which an imagined pixel is the decoded future's
  latent_channels: 4    # the sizes must match the policy's imagination.world_model to load into MemoryVLA++
  vae_channels: [16, 32, 32, 32]
  unet_channels: [32, 64]
  text_width: 64
  max_prompt_bytes: 96
  train_steps: 100      # diffusion steps of the noise schedule
stride: 1
steps: 1500
vae_steps: 200          # the autoencoder alone first; then it is frozen and the video UNet trains on its latents
batch: 16               # per rank
lr: 1e-3
seed: 0
held_out_every: 5       # episodes whose id % held_out_every == 0 are held out for the metrics
eval_clips: 24          # held-out clips per task
eval_steps_full: 10     # "full" denoising for the figure and metrics (1 step is the policy's)
checkpoint_every: 100
resume: true
progress: true
logger: csv             # csv | tensorboard (pip install "mvla_rl[tb]") | wandb (pip install "mvla_rl[wandb]")
out_dir: runs/world_model

hydra:
  run:
    dir: .
  output_subdir: null
