# Policy call latency: python recipes/bench_policy_speed.py
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

batches: [1, 8]
calls: 20          # timed calls per measurement
repeats: 5         # alternating rounds; the median round is reported
threads: 2
timed: true       # false: FLOPs only
image_size: 64     # the default config's; the CPU recipes (benchmark, demo) train at 32
overrides: {}      # PolicyConfig fields for every variant: +overrides.cognition.width=512
out: results/bench_policy_speed.json

hydra:
  run:
    dir: .
  output_subdir: null
