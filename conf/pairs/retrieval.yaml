# Global-descriptor retrieval: XFeat (shipped weights), cosine top-k. descriptor: vlad (default) is VLAD of
# XFeat's sparse keypoint descriptors over a 64-word vocabulary learned on the collection itself (seeded
# spherical k-means); mean | gem pool XFeat's dense features (mean was the default before). Recall of the
# verified pairs the final models use, per descriptor and top_k: docs/performance.md "Pairs for large
# collections" (python -m dfsfm.eval.pair_recall).
_target_: dfsfm.sfm.pairs.RetrievalPairs
top_k: 10            # neighbours per image (min(top_k, n-1)); the union is symmetric
descriptor: vlad     # vlad | mean | gem (signed generalised mean of the dense features)
resize_max: null     # longest edge of the descriptor network input; null: vlad 1024, mean / gem 512
gem_p: 3.0           # gem only
vlad_centres: 64     # vlad: vocabulary size (a descriptor of 64 x 64 floats)
vlad_keypoints: 4096 # vlad: sparse keypoints per image
seed: 0              # vlad: k-means seed (deterministic)
query_expansion: 3   # each descriptor plus its 3 most similar before the top-k (0: off)
prescreen_min_inliers: 0  # > 0: drop selected pairs with fewer sparse XFeat inliers (the orientation stage's
                          # matcher, best quarter turn); off: no threshold was safe on the measured scenes
device: cpu
