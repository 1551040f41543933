# Real calibrated scenes (scene folders with intrins/ and poses/), ground-truth tracks from SIFT
# triangulated with the known poses (dfsfm/sfm/real_tracks.py), and the frozen backbone's features
# cached around them (dfsfm/data/feature_cache.py). Needs model.net.backbone=disk
# model.net.train_backbone=false model.net.fusion=linear. Validation scenes are left out of training.
_target_: dfsfm.data.feature_cache.CachedTrackDataModule
train:
  - ../shared/data/train_real        # every scene folder inside, minus the val scenes
val:
  - ../shared/data/train_real/kitti_seq2
  - ../shared/data/train_real/robovision_2016_10_24__18_27_55
cache_dir: outputs/real_tracks_cache  # tracks (.npz) and feature windows (.npy, float16)
max_edge: 1024            # images at most this size (the refiner's refine.max_edge)
min_views: 3
max_error: 0.7            # px: every observation of a track reprojects within this
max_tracks: 3000          # per scene
items: 2000               # items per epoch, each tracks_per_item tracks of one scene
val_items: 40
batch_size: 1
num_workers: 0
max_views: 6
tracks_per_item: 64
perturbation: 4.0         # the largest per-axis error of r = 8 quantization
track_builder:            # ground-truth tracks of a scene folder, built with COLMAP
  _target_: dfsfm.sfm.real_tracks.build_real_tracks
  _partial_: true
