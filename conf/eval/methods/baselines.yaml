# Detector-based baselines and the detector-free pipeline, coarse and refined, on the same bags.
sift: [matcher=sift, refine.iterations=0]
aliked_lightglue: [matcher=aliked_lightglue, refine.iterations=0]
dfsfm_coarse: [refine.iterations=0]
dfsfm_refined: [refine.iterations=2]
