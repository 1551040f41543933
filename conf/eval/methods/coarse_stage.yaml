# The coarse stage on real photos: incremental vs global mapping, with and without the match
# filters (two-way consistency + dark uniform background); incremental without the orientation
# estimate, the weak-pair pruning, the 4-degree initial angle, mapping retries and the held radial
# distortion (the options before them); incremental and refined with the radial distortion always
# refined (camera.distortion=refine, COLMAP's behaviour) against the refined default.
incremental: [refine.iterations=0]
incremental_filters: [refine.iterations=0, filters.mutual=true, filters.background.enabled=true]
global: [refine.iterations=0, mapping.mapper=global]
global_filters: [refine.iterations=0, mapping.mapper=global, filters.mutual=true, filters.background.enabled=true]
incremental_free_k: [refine.iterations=0, camera.distortion=refine]
incremental_before: [refine.iterations=0, orientation.mode=upright, verification.weak_pair_min_inlier_ratio=0, mapping.attempts=1,
                     mapping.init_min_tri_angle=16, camera.distortion=refine]
dfsfm_refined: [refine.iterations=2]
dfsfm_refined_free_k: [refine.iterations=2, camera.distortion=refine]
