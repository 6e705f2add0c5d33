# Where grasps fail on a pick task, on validation seeds: python tools/diagnose_grasp.py checkpoint=RUN/best
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

checkpoint: expert         # a policy checkpoint directory, or expert (the scripted expert: the reference)
task: ConveyorPickMid
demos: null                # the checkpoint's demos: their seeds are never played (null: none)
episodes: 10               # validation episodes (neither demo nor test seeds)
num_envs: 5
image_size: 32             # the expert's renders (a checkpoint uses its own)
overrides: {execution: {ensemble_chunks: 1}}   # the benchmark's protocol: each step's own chunk
out: outputs/diagnose_grasp.json

hydra:
  run:
    dir: .
  output_subdir: null
