# Real MegaDepth in the LoFTR / D2-Net preprocessed layout. Set the two folders:
#   data.train.0.scene_info_dir=/data/megadepth/scene_info data.train.0.root=/data/megadepth
_target_: dfsfm.data.datamodule.TrackBagDataModule
train:
  - scene_info_dir: ???   # folder of <scene>.npz files; the paper's exclusion list applies
    root: ???             # folder the image_paths / depth_paths are relative to
val:
  - scene_info_dir: ???
    root: ???
    exclude: []
synthetic: null
bags_per_scene: 2000      # the paper
val_bags_per_scene: 20
batch_size: 8             # the paper (per step, over all GPUs)
num_workers: 8
max_views: 6
max_edge: 840
max_tracks: 512
perturbation: 7.0
covisibility: auto        # points (scene 3D points) | depth (warped depth maps) | auto
