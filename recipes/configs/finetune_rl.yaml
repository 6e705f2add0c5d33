# RL fine-tuning (DPPO-style PPO): python recipes/finetune_rl.py policy=runs/imitation/memoryvla/final task=ShellGameTouch
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

policy: runs/imitation/memoryvla/final
task: ShellGameTouch
reward: success            # success (sparse: the success flag) | env (the env's own reward; dm-control's can be dense) | score (step-wise score gain / 100) | shaped (success + score)
num_envs: 8
workers: 0                 # rollout processes: 0 = one in-process Collector; >= 2 = a MultiSyncCollector (num_envs / workers scenes each)
steps_per_env: 32          # policy calls per iteration = num_envs * steps_per_env
iterations: 100
max_minutes: 30
epochs: 4
minibatch: 64
lr_actor: 1e-5
lr_critic: 1e-3
critic_warmup: 3           # iterations that fit only the critic before the actor moves (DPPO's burn-in)
train_expert_only: true    # update the action expert (and the critic); the encoder and memory stay frozen
dppo:
  finetune_steps: 2        # the last K of the DDIM steps are the Gaussian policy
  min_std: 0.1
  act_steps: 1              # actions of each chunk executed per policy call (one MDP step; rewards summed)
  clip_epsilon: 0.01       # DPPO's PPO clip for the fine-tuned denoising steps (0.1 moved the policy too far per iteration)
  log_ratio: mean          # PPO's log-ratio over the executed action entries: mean (DPPO's; the clip is per entry) | sum (the joint ratio; 16x tighter for 8 x 2 entries)
  critic_coef: 0.5
  bc_coef: 0.0             # > 0: add bc_coef x the diffusion BC loss on demo batches (needs bc_dataset)
  gamma: 0.99
  lmbda: 0.95
bc_dataset: null           # the demo dataset of the behaviour-cloning regulariser
bc_batch: 4                # demo groups per PPO minibatch
bc_window: 8               # frames per group
eval_every: 5
eval_episodes: 50          # per evaluation: test seeds before / after, validation seeds every eval_every iterations
eval_envs: 10
seed: 0
resume: true
out_dir: runs/rl/${task}
logger: csv                # csv | tensorboard (pip install "mvla_rl[tb]") | wandb (pip install "mvla_rl[wandb]")
results: results/rl_finetune.json

hydra:
  run:
    dir: .
  output_subdir: null
