# The hard-scene benchmark's rows: dfsfm (its coarse model is iteration 0 of the per-iteration
# table), the same matches unquantized and unrefined, and the detector-based peers.
dfsfm: []
dfsfm_unquantized: [quantization.r=0, refine.iterations=0, mapping.fallback_matcher=null]  # XFeat*'s matches only
sift: [matcher=sift, refine.iterations=0]
sift_global: [matcher=sift, mapping.mapper=global, refine.iterations=0]
aliked_lightglue: [matcher=aliked_lightglue, refine.iterations=0]
