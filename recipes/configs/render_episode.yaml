# An expert episode as a video: python recipes/render_episode.py task=PickPlace out=pick.gif
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

task: ShellGameTouch
seed: 0
image_size: 128
out: videos/${task}_s${seed}.mp4   # .mp4 or .gif
fps: 10
strip: null        # optional PNG path: a strip of frames across the episode
strip_frames: 6

hydra:
  run:
    dir: .
  output_subdir: null
