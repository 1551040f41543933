# Photos warped by random homographies with photometric changes (dfsfm/data/homography.py): exact
# ground truth, unlimited bags. photos: image files or folders, or skimage (scikit-image's photos).
_target_: dfsfm.data.datamodule.TrackBagDataModule
homography:
  photos: skimage
  bags: 2000
  val_bags: 20
  size: [480, 360]
  strength: 0.25
  photometric: true
batch_size: 1
num_workers: 0
max_views: 5
max_tracks: 128
perturbation: 4.0
