# Imitation training: python recipes/train_imitation.py datasets=[data/demos/...] [policy=NAME] [key=value ...]
# Every field and its default come from mvla_rl.training.imitation.TrainConfig and, under
# policy., from the chosen preset's PolicyConfig (policy.memory.length=4); --help lists them
# with their docs. This file sets only what differs from those defaults.
defaults:
  - imitation_schema
  - policy: memoryvla        # reactive | memoryvla | memoryvla_pp | lstm | framestack4 | framestack8
  - _self_
  - optional preset: null    # preset=gpu
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

out_dir: runs/imitation/${policy.name}

hydra:
  run:
    dir: .
  output_subdir: null
  help:
    template: ${imitation_help:}
