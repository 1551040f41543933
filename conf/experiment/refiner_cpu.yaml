# @package _global_
# The shipped checkpoint's recipe (dfsfm/models/weights/refiner_synthetic.pt): synthetic textured
# and texture-poor scenes; the from-scratch CNN with 32 channels; the paper's patch p = 15, search
# w = 7 and n = 2 attention blocks; trained on CPU (2 cores: about 1.2 s per step).
defaults:
  - override /data: synthetic
  - override /trainer: cpu
data:
  synthetic:
    root: outputs/train_scenes
    train_seeds: [100, 101, 102, 103, 104, 105, 106, 107]
    val_seeds: [200]
    num_views: 12
    width: 320
    height: 240
    orbit_arc_deg: 180.0
  bags_per_scene: 60
  val_bags_per_scene: 8
  batch_size: 1
  max_views: 5
  max_tracks: 96
  perturbation: 4.0         # the largest per-axis error of r = 8 quantization
model:
  lr_backbone: 5.0e-4
  lr_attention: 1.0e-3
  heatmap_every: 500
  net:
    backbone: cnn
    dim: 32
trainer:
  max_steps: 3000
  val_check_interval: 250
