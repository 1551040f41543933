# @package _global_
# The shipped refiner's recipe (dfsfm/models/weights/refiner_disk.pt): DISK's pretrained U-Net,
# frozen, its full-resolution descriptors cached around real ground-truth tracks (train_real);
# a per-pixel linear map of the descriptors that starts as the identity, a sharp initial softmax
# temperature and a local soft-argmax read-out, so that training starts from DISK's own correlation.
defaults:
  - override /data: real_cached
  - override /trainer: cpu
model:
  lr_backbone: 1.0e-4     # the linear map (the U-Net is frozen)
  lr_attention: 2.0e-4
  heatmap_every: 500
  net:
    backbone: disk
    train_backbone: false
    fusion: linear
    dim: 128
    patch: 15
    search: 1             # no reference-location search (see docs/refiner.md, the refiner on real tracks)
    temperature: 0.02
    readout_radius: 2
    pos_scale: 0.0
    use_transformer: false
trainer:
  max_steps: 3000
  val_check_interval: 250
