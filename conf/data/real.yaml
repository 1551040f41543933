# Real calibrated scene folders (intrins/, poses/): ground-truth tracks from COLMAP SIFT triangulated
# with the known poses held fixed (dfsfm/sfm/real_tracks.py), bags by co-visibility. Images are
# loaded for every bag, so any backbone trains on them (for a frozen DISK backbone, data=real_cached
# is an order of magnitude faster). Validation scenes are left out of training.
_target_: dfsfm.data.datamodule.TrackBagDataModule
real:
  train: [../shared/data/train_real]
  val: [../shared/data/train_real/kitti_seq2, ../shared/data/train_real/robovision_2016_10_24__18_27_55]
  max_edge: 1024
  min_views: 3
  max_error: 0.7
  max_tracks: 3000
  cache_dir: outputs/real_tracks_cache
bags_per_scene: 100
val_bags_per_scene: 10
batch_size: 1
num_workers: 0
max_views: 5
max_tracks: 128
perturbation: 4.0
track_builder:            # ground-truth tracks of a scene folder, built with COLMAP
  _target_: dfsfm.sfm.real_tracks.build_real_tracks
  _partial_: true
