# Expert demonstrations for imitation: python recipes/collect_demos.py tasks=[ShellGameTouch] episodes=50
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

tasks: [ShellGameTouch]   # one name or a list: episodes of every task in one dataset
episodes: 20              # per task
seed: 0                   # episode i of a task has seed episode_seed(seed, task, i)
workers: 2                # collection processes
image_size: 64            # 16..224
wrist_camera: false
memoryless: false         # the expert that forgets the cue (a near-chance reference)
action_noise: 0.0         # std of AR(1) noise on the executed translation, the expert's action recorded (DART)
noise_correlation: 0.0    # step-to-step correlation of that noise, in [0, 1)
oracle_dir: null          # dm-control tasks: <oracle_dir>/<task>.zip (recipes/dmc_oracle_demos.py)
out_dir: data/demos/${join:${tasks}}_s${seed}_n${episodes}

hydra:
  run:
    dir: .
  output_subdir: null
