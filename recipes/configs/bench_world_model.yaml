# The world model against copying the frame, per task and image size: python recipes/bench_world_model.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

tasks: [InterceptMedium, ConveyorPickMid]   # the dynamic tasks MemoryVLA++ is tested on
image_sizes: [32, 64]
episodes: 100              # demos per task and size (seed 0's layouts)
adapt:                     # WorldModelTrainConfig fields (the table imagination's adaptation)
  steps: 1500
  vae_steps: 200
  batch: 16
  eval_clips: 24           # held-out clips per task
  progress: false
out_dir: outputs/bench_world_model   # demos and adapted models per size (a rerun resumes)
out: results/bench_world_model.json

hydra:
  run:
    dir: .
  output_subdir: null
