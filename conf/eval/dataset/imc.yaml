# Image Matching Challenge phototourism: <root>/<scene>/set_100/images/*.jpg,
# set_100/calibration/calibration_<stem>.h5 (K, R, T), set_100/sub_set/<k>bag_<id>.txt.
name: imc
type: imc
root: ???
scenes: null
subset_dir: set_100
bags:
  lists: sub_set         # relative to <scene>/<subset_dir>
  sizes: [5, 10, 25]
  per_size: 3            # the first 3 bags of each size (IMC ships 100/50/25)
  seed: 0
