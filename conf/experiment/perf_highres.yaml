# @package _global_
# The performance harness on a 25-view collection of 6 MP renders (3072 x 2048, textured, a 120-degree
# arc), dfsfm beside COLMAP + SIFT with the same exhaustive pairs: the size where refinement's feature
# maps no longer fit refine.feature_memory_mb. Rendered once into perf.cache_dir (about 15 minutes on 2 cores):
#   python eval.py task=perf experiment=perf_highres
task: perf
output: outputs/perf_highres
perf:
  synthetic:
    views: []
  rendered:
    highres25: {seed: 0, num_views: 25, width: 3072, height: 2048, orbit_arc_deg: 120.0, texture: textured}
