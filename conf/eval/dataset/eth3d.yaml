# ETH3D (high-res multi-view, DSLR, undistorted): <root>/<scene>/images/dslr_images_undistorted/,
# dslr_calibration_undistorted/{cameras,images,points3D}.txt, dslr_scan_eval/ (scans + scan_alignment.mlp).
# Triangulation: the reconstruction is aligned to the GT poses (Umeyama on camera centres), then
# accuracy / completeness against the scans at 1 / 2 / 5 cm.
name: eth3d
type: eth3d
root: ???
scenes: null
bags: null
triangulation:
  thresholds: [0.01, 0.02, 0.05]   # metres
  relative: false
  max_gt_points: 2000000           # random subsample (seeded) of the scans
