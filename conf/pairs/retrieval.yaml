# Global-descriptor retrieval: XFeat dense features (shipped weights), pooled, cosine top-k.
_target_: dfsfm.sfm.pairs.RetrievalPairs
top_k: 10          # neighbours per image (min(top_k, n-1)); the union is symmetric
resize_max: 512    # longest edge of the descriptor network input
pooling: mean      # mean | gem (signed generalised mean)
gem_p: 3.0
device: cpu
