# `python sfm.py --help` (selected in conf/sfm.yaml: override hydra/help: sfm). One screen: at most
# 45 lines of at most 100 columns; every option and example here is checked by tests/test_help.py.
app_name: sfm.py
header: |
  sfm.py - detector-free Structure from Motion of a folder of images.
    Matches the image pairs (semi-dense XFeat* by default), snaps the matches to a grid, builds a
    coarse COLMAP model, then refines the tracks with the learned multi-view refiner and adjusts the
    model again. The output folder gets refined/ (COLMAP binary), refined.ply, coarse/,
    summary.json and report.html (the run in one page: open it in a browser).
footer: |-
  Full config: conf/sfm.yaml and conf/<group>/ (each key explained there); every key is set the
  same way, by its dotted path (e.g. refine.max_error=2). python sfm.py --cfg job [overrides]
  prints the composed config. More in the README: "Reconstruct your own images".
template: |-
  ${hydra.help.header}
  Usage: python sfm.py images=PATH output=DIR [overrides]     (no images: a small synthetic demo)

  Input and output
    images=PATH              a folder of images, or a scene folder (images/, intrins/, poses/)
    output=DIR               the run folder (default outputs/sfm; an older run moves to previous/)
    match_cache=DIR          the match cache (default <output>/cache); runs may share one
    report=false             no report.html
  Matching
    matcher=xfeat_star|loftr|eloftr|aliked_lightglue|disk_lightglue|xfeat_aliked|sift  (conf/)
    matcher.weights=PATH     loftr, eloftr: a local checkpoint (required; nothing is downloaded)
    pairs=exhaustive|sequential|retrieval|auto   all, by name, by look; auto: all up to 50
    pairs.window=5           sequential: each image with the next 5 (natural name order)
    pairs.top_k=10           retrieval: neighbours per image by global descriptor
    quantization.r=8         grid cell in px; 0 keeps raw sub-pixel keypoints
  Cameras and mapping
    camera.mode=auto|single|per_image   one camera, one per image size, or one per image
    camera.known_intrinsics=true        the scene folder's intrins/ (PINHOLE, kept fixed)
    mapping.mapper=incremental|global|known_poses   COLMAP, GLOMAP, or the scene folder's poses/
    mapping.fallback_matcher=null   no second matcher (ALIKED) where views are left out
  Refinement
    refine.iterations=2      refinement iterations; 0 stops at the coarse model
    refine.refiner=learned|ncc|none   the refiner, classical patch alignment, or adjustment only
    refine.input_model=DIR   refine this COLMAP model instead (with refine.database=DB)
    refine.device=auto|cpu|cuda   where the refiner runs; matcher.device=cpu|cuda the matcher
  Run
    seed=0                   random seed of the run
    num_threads=-1           COLMAP threads (-1: all cores)
    mapping.num_threads=1    the mappers' threads (1: a rerun builds the same model)
    engine=local|ray         ray: matching and refinement on Ray workers (docs/cluster.md)

  Examples
    python sfm.py images=path/to/photos output=outputs/myscene
    python sfm.py images=path/to/frames output=outputs/frames pairs=sequential pairs.window=8
    python sfm.py images=path/to/scene output=outputs/posed mapping.mapper=known_poses

  ${hydra.help.footer}
