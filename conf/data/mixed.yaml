# Every source at once, mixed by weight: real calibrated scenes (train_real), homographies of photos
# (the training scenes' own images and scikit-image's) and synthetic renders. Add MegaDepth with
# data.train=[{scene_info_dir: ..., root: ...}] and a weights.megadepth entry.
defaults:
  - real
  - _self_
homography:
  photos: [skimage, ../shared/data/train_real/fox/images]
  bags: 1000
  val_bags: 10
synthetic:
  root: outputs/train_scenes
  train_seeds: [100, 101, 102, 103]
  val_seeds: [200]
  variants: [textured, texture_poor]
  num_views: 10
  width: 480
  height: 360
  orbit_arc_deg: 180.0
bags_per_scene: 60
weights: {real: 0.5, homography: 0.3, synthetic: 0.2}
