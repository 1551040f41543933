# Track bags from generated synthetic scenes (textured and texture-poor), cached under root.
_target_: dfsfm.data.datamodule.TrackBagDataModule
synthetic:
  root: outputs/train_scenes
  train_seeds: [100, 101, 102, 103]
  val_seeds: [200]
  variants: [textured, texture_poor]
  num_views: 10
  width: 480
  height: 360
  orbit_arc_deg: 180.0
bags_per_scene: 40
val_bags_per_scene: 6
batch_size: 2
num_workers: 0
max_views: 6
max_edge: 840
max_tracks: 128
perturbation: 7.0
covisibility: auto        # points (scene 3D points) | depth (warped depth maps) | auto
