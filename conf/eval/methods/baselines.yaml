# Detector-based baselines and the detector-free pipeline on the same bags.
# The refined row arrives with track refinement: `dfsfm_refined: [refine.iterations=2]`.
sift: [matcher=sift]
aliked_lightglue: [matcher=aliked_lightglue]
dfsfm_coarse: [refine.iterations=0]
