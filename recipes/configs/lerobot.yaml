# LeRobot datasets: python recipes/lerobot.py direction=import|export source=DIR out=NEW_DIR
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

direction: import          # import: LeRobot -> demo dataset | export: demo dataset -> LeRobot
source: null
out: null
version: v3.0              # export: LeRobot codebase_version, v3.0 | v2.1 (import reads either)
fps: 10                    # export: the suite's control rate
camera: image              # import: observation.images.<camera> becomes ("observation", "image")
task: null                 # import: the task name in the card (default: the source directory's name)

hydra:
  run:
    dir: .
  output_subdir: null
