# Evaluate a checkpoint: python recipes/evaluate.py policy=runs/imitation/memoryvla/final tasks=[ShellGameTouch]
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

policy: runs/imitation/memoryvla/final
tasks: [ShellGameTouch]
episodes: 100              # per task, on held-out seeds
num_envs: 10               # scenes stepped together
workers: 0                 # 0: one process (Collector); >= 2: MultiSyncCollector over that many processes
backend: processes         # processes | ray (TorchRL RayCollector, workers >= 2)
ray_address: null          # ray: join a running cluster (auto, ray://host:10001); null starts a local one
video_episodes: 1
figure: true               # the memory-attention figure (policies with memory)
seed: 0                    # the policy's sampling seed
overrides: {}              # config fields that leave the weights as they are, e.g. +overrides.execution.ensemble_chunks=1
out_dir: ${policy}/eval

hydra:
  run:
    dir: .
  output_subdir: null
