# What quantization costs once the tracks are refined: the quantization grid r = 8 (the default,
# the row named dfsfm so that it shares the default runs), 4, 2 and 0, each refined twice, and the
# same matches unquantized and unrefined (the bar the refined model must clear). The RANSAC and
# mapping thresholds follow r (auto: r / 2, 4 px at r = 0).
dfsfm: []
r4: [quantization.r=4]
r2: [quantization.r=2]
r0: [quantization.r=0]
r0_unrefined: [quantization.r=0, refine.iterations=0, mapping.fallback_matcher=null]  # XFeat*'s matches only
