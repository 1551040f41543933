# Detector-based baselines and the detector-free pipeline, coarse and refined, on the same bags.
sift: [matcher=sift, refine.iterations=0]
aliked_lightglue: [matcher=aliked_lightglue, refine.iterations=0]
dfsfm_unquantized: [quantization.r=0, refine.iterations=0, mapping.fallback_matcher=null]   # the same matcher (and no other), raw sub-pixel keypoints, no refinement
dfsfm_coarse: [refine.iterations=0]
dfsfm_ncc: [refine.iterations=2, refine.refiner=ncc]          # refinement with the classical NCC alignment
dfsfm_refined: [refine.iterations=2]
