# What does imagination carry? python tools/probe_imagination.py checkpoint=... dataset=...
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

checkpoint: ???            # a trained MemoryVLA++ (or any policy: its token sets that exist)
dataset: ???               # demos of the task (held-out episodes: not the policy's training ones)
task: InterceptMedium
field: null                # the privileged position read out (null: the task's first '*_pos')
horizons: [1, 2, 3, 4, 5, 6, 7, 8]
episodes: 100              # the task's first episodes used
train_fraction: 0.75       # of them, fitted on; the rest scored
episodes_at_once: 8        # replayed together (memory: frames x tokens)
seed: 0
out: outputs/probe_imagination.json
figure: outputs/probe_imagination.png

hydra:
  run:
    dir: .
  output_subdir: null
