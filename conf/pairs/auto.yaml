# Every pair up to max_exhaustive images; above, global-descriptor retrieval (as retrieval.yaml):
# exhaustive pairs grow with the square of the images, and most of a large collection's do not overlap.
_target_: dfsfm.sfm.pairs.AutoPairs
max_exhaustive: 50   # images; at most this many: all n(n-1)/2 pairs
top_k: 20            # above: neighbours per image (the union is symmetric)
descriptor: vlad     # vlad | mean | gem, see retrieval.yaml
resize_max: null     # null: vlad 1024, mean / gem 512
gem_p: 3.0
vlad_centres: 64
vlad_keypoints: 4096
seed: 0
query_expansion: 3   # each descriptor plus its 3 most similar before the top-k (0: off)
prescreen_min_inliers: 0  # off (see retrieval.yaml)
device: cpu
