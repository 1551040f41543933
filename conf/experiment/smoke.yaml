# @package _global_
# A few minutes on CPU: tiny synthetic scenes, a small network, a short run.
defaults:
  - override /data: synthetic
  - override /trainer: cpu
data:
  synthetic:
    root: outputs/train_scenes_smoke
    train_seeds: [100]
    val_seeds: [200]
    num_views: 5
    width: 240
    height: 180
  bags_per_scene: 8
  val_bags_per_scene: 2
  max_tracks: 48
model:
  net:
    dim: 32
    patch: 9
    search: 5
trainer:
  max_steps: 30
  val_check_interval: 15
