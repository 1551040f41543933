# Every pair up to max_exhaustive images; above, global-descriptor retrieval (as retrieval.yaml):
# exhaustive pairs grow with the square of the images, and most of a large collection's do not overlap.
_target_: dfsfm.sfm.pairs.AutoPairs
max_exhaustive: 50   # images; at most this many: all n(n-1)/2 pairs
top_k: 20            # above: neighbours per image (the union is symmetric)
descriptor: vlad     # vlad | mean | gem, see retrieval.yaml
resize_max: 512
gem_p: 3.0
vlad_centres: 16
vlad_keypoints: 1024
seed: 0
prescreen_min_inliers: 0  # off (see retrieval.yaml)
device: cpu
