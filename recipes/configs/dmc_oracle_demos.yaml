# dm-control demos from an SB3 oracle: python recipes/dmc_oracle_demos.py tasks=[reacher-easy]
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

tasks: [reacher-easy, point_mass-easy]
oracle_steps:              # SAC env steps on the state, per task (or one number for all)
  reacher-easy: 30000      # 70% of held-out episodes (README)
  point_mass-easy: 100000  # 100%; at 30,000 it reached 10%
oracle_minutes: 0          # or a wall-clock budget per oracle (0: none)
oracle_reward: shaped      # shaped (1 on success - distance to the target) | task (dm-control's)
oracle_dir: data/oracles_${oracle_reward}   # a saved oracle is reused: one folder per reward
eval_episodes: 20          # held-out seeds, in the pixel env
eval_envs: 4
episodes: 50               # demos per task
workers: 1
image_size: 64
seed: 0
out_dir: data/demos/dmc_${join:${tasks}}_s${seed}_n${episodes}

hydra:
  run:
    dir: .
  output_subdir: null
