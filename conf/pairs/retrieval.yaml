# Global-descriptor retrieval: XFeat (shipped weights), cosine top-k. descriptor: vlad (default) is VLAD of
# XFeat's sparse keypoint descriptors over a 16-word vocabulary learned on the collection itself (seeded
# k-means); mean | gem pool XFeat's dense features (the earlier default, mean). Recall of the pairs the
# final models use, per descriptor: docs/performance.md "Pairs for large collections".
_target_: dfsfm.sfm.pairs.RetrievalPairs
top_k: 10          # neighbours per image (min(top_k, n-1)); the union is symmetric
descriptor: vlad   # vlad | mean | gem (signed generalised mean of the dense features)
resize_max: 512    # longest edge of the descriptor network input
gem_p: 3.0         # gem only
vlad_centres: 16   # vlad: vocabulary size (descriptor of 16 x 64 = 1024 floats)
vlad_keypoints: 1024  # vlad: sparse keypoints per image
seed: 0            # vlad: k-means seed (deterministic)
prescreen_min_inliers: 0  # > 0: drop selected pairs with fewer sparse XFeat inliers (orientation's matcher);
                          # off: no threshold was safe on the measured scenes (see the doc above)
device: cpu
