# python sfm.py images=PATH output=DIR [overrides]
# With no images= it reconstructs the small synthetic demo scene (generated once, see `demo`).
defaults:
  - matcher: xfeat_star
  - pairs: exhaustive
  - engine: local         # engine=ray: matching and refinement on Ray workers (conf/engine/, docs/cluster.md)
  - override hydra/job_logging: console
  - override hydra/help: sfm   # python sfm.py --help: conf/hydra/help/sfm.yaml
  - _self_

images: null            # a folder of images, or a scene folder (images/ inside)
output: outputs/sfm     # run folder: cache/, database.db, coarse/, refined_iter<k>/, refined/, *.ply, summary.json
match_cache: null       # match cache folder (null: <output>/cache); runs on the same images may share one, one process at a time
seed: 0
num_threads: -1         # COLMAP threads (-1: all cores)
report: true            # <output>/report.html: the model in 3D, images, stages, refinement, example tracks
verbose: false          # COLMAP's own log

quantization:
  r: 8                  # grid cell in pixels: round(x / r) * r; 0 = raw sub-pixel keypoints
  detector_r: 0         # the same for detector-based matchers (aliked/disk_lightglue): their keypoints repeat

orientation:            # cameras rolled by 90/180/270 deg (XFeat*, LoFTR, ALIKED, DISK only match upright pairs)
  mode: auto            # auto: find each image's quarter turn (XFeat sparse matches of every pair, 4 turns); upright: as stored
  resize_max: 320       # px, longest side for the orientation test
  top_k: 1024           # keypoints per image and turn
  min_inliers: 30       # a pair votes for a turn with at least this many fundamental-matrix inliers ...
  margin: 1.5           # ... and this many times the next-best turn's

filters:                # between matching and quantization; counts removed go to summary.json
  min_score: 0.0        # extra confidence threshold on the matcher's scores
  mutual: false         # match each pair both ways, keep matches both directions agree on
  mutual_tolerance: 4.0 # px
  background:           # drop matches on nearly uniform dark regions (studio backdrops)
    enabled: false
    dark: 30.0          # mean 8-bit intensity below this ...
    flat: 4.0           # ... and local standard deviation below this
    window: 9           # px box for the local statistics

camera:
  mode: auto            # auto (single when size and EXIF camera agree) | single (one per image size) | per_image
  known_intrinsics: false  # true: PINHOLE from the scene folder's intrins/, kept fixed
  focal_prior_factor: 1.2  # focal = factor * max(W, H) when EXIF has none (COLMAP's default)
  plausible_focal_ratio: [0.25, 6.0]  # refined focal / max(W, H) outside this is flagged in summary.json
  distortion: auto      # radial distortion k: auto | refine (COLMAP's behaviour) | fixed (0, in mapping and refinement).
                        # auto holds k at 0 where the observations stay near the centre, where k and the focal length
                        # move points alike and a free k drags the focal off; else k is refined
  distortion_min_outer: 0.2  # auto, refinement: k refined when at least this fraction of the coarse model's observations
                             # lie beyond 0.6 x the half-diagonal from the centre (a uniform spread puts 41 % there)
  distortion_min_outer_mapping: 0.1  # auto, mapping (quantized keypoints only): the same on the verified matches
  principal_point: auto  # refinement's bundle adjustments: auto | refine | fixed (held at the image centre, COLMAP's).
                         # auto refines it where the tracks move it clearly off the centre (cropped or decentred
                         # images), solving once with it free in the last refinement iteration:
  principal_point_min_shift: 0.015   # auto (last refinement iteration): by at least this x the longest image side ...
  principal_point_min_shift_px: 4.0  # ... and this many pixels ...
  principal_point_min_significance: 10.0  # ... and this many standard deviations (bundle adjustment covariance, which
                                         # sees only noise: thin texture-poor models pull a centred one 4 sigma off) ...
  principal_point_max_shift: 0.1     # ... and at most this x the side (beyond: a camera running away);
                                     # below the min_shift fraction of the side it is refined only when ...
  principal_point_min_effect: 0.25   # ... the systematic residual the free point explains per image coordinate is at
                                     # least this many noise standard deviations (its Mahalanobis shift / sqrt(2 x
                                     # observations): a centred camera's pull stays near 0.1, however many observations)

verification:
  ransac_max_error: auto  # px, or auto: half of quantization.r (4 px for r = 8; 4 px when r = 0)
  min_num_inliers: 15
  min_inlier_ratio: 0.3 # of a pair's matches (COLMAP's verification)
  max_num_trials: 10000 # RANSAC samples per model at most (COLMAP's); pairs that do not overlap cost all of them
  shared_focal: true    # pairs of one camera also solve for its shared focal length (COLMAP's); false: as two
                        # cameras, ~5x faster verification on pairs that do not overlap, but far worse models on
                        # real photos (entry_p10 AUC@5 93.5 -> 1.2; docs/performance.md)
  weak_pair_min_inlier_ratio: 0.6  # a pair below this ratio is dropped unless it is among the keep_top_k pairs with
  keep_top_k: 5                    # most inliers of both its images (0 ratio: keep all); wrong semi-dense matches
                                   # of views that do not overlap, or of a symmetric object's far side, fit F at 30-50 %

mapping:
  mapper: incremental   # incremental (COLMAP) | global (GLOMAP) | known_poses (scene folder poses + intrinsics, fixed)
  max_error: auto       # px, or auto (as verification): initial pair, triangulation, filtering (absolute pose: 3x)
  min_num_matches: 15
  min_model_size: 3
  attempts: 3           # incremental: a model that leaves images out is rebuilt with the next seeds; the best is kept
  min_attempts: 2       # incremental: this many attempts even when the first registers every image (the best: most
                        # images, then most points), on collections of at most min_attempts_max_images. With the
                        # focal length free an attempt can build a depth-reversed model that explains every verified
                        # pair and triangulates fewer matches (docs/hard-scenes.md)
  min_attempts_max_images: 100
  fallback: global      # incremental, still leaving images out: the global mapper's model is kept instead when it
                        # registers more images and explains >= checks.min_explained_pairs of its verified pairs
                        # (none: off)
  fallback_matcher: aliked_lightglue  # where images are still left out (or no model is built), the coarse stage
                        # again with this matcher (conf/matcher/); its model is kept when it registers more images and
                        # explains >= checks.min_explained_pairs of its verified pairs. XFeat*'s matches of views
                        # 40 deg apart are too imprecise to chain (docs/hard-scenes.md). null: off
  retry_scales: [1.0, 2.0]  # where XFeat*'s best coarse model leaves images out or explains less than
                        # checks.min_explained_inliers of its verified pairs' inliers, the coarse stage again with
                        # XFeat* at these pyramid scales (2.0: twice the image size); its model is kept when it
                        # registers at least as many images and explains a larger share. Low-textured rings: mean
                        # AUC@3 19.3 -> 35.3 (docs/hard-scenes.md); the development scenes do not trigger it. It
                        # runs in a child process: a native crash there leaves the first model. null: off
  init_min_tri_angle: 4.0  # degrees; COLMAP's 16 finds no initial pair in small-baseline captures (5 views within 5 deg)
  complete_min_num_inliers: 15  # incremental, still leaving images out after the fallback: the best model is continued with COLMAP's
                        # registration threshold lowered from 30 2D-3D inliers to this, and kept when it registers
                        # more images on checks.min_image_points points and explains as large a share of its
                        # verified pairs' inliers (at least checks.min_explained_inliers, or the first model's
                        # share where that is lower), its focal inside camera.plausible_focal_ratio. null: off
  num_threads: 1        # the mappers' threads (the incremental mapper's attempts and completion, the global mapper).
                        # On more than one their models differ from run to run on the same matches (the shiny render:
                        # 8 or 10 views, AUC@3 21.7 to 55.9); on one a rerun builds the same model. The incremental
                        # attempts made whatever the first gives run side by side, one per core. -1: the run's num_threads

checks:                 # the final model against its evidence (sfm/evidence.py): a failed check is a warning
  min_explained_pairs: 0.7  # the verified pairs of registered images the model explains, at least this share ...
  pair_min_explained: 0.5   # ... a pair is explained when this share of its inlier matches ...
  pair_max_error_px: 8.0    # ... lie within this Sampson distance of the model's epipolar geometry
  min_explained_inliers: 0.95  # and the explained pairs hold at least this share of all their inlier matches: a wrong
                               # model can explain most pairs yet leave out strong ones (docs/hard-scenes.md)
  strongest_pairs: true     # and every registered image's strongest verified pair (most inliers) is explained: a
                            # model that leaves one out is broken at that image, even where the shares pass
  min_observations_per_image: 100  # fewer observations per registered image is too little evidence
  min_image_points: 15      # a registered image resting on fewer of the model's points has a pose they do not fix
  focal_max_rel_sigma: 0.05 # a focal length whose standard deviation (final bundle adjustment) exceeds this fraction
                            # is not determined by the tracks (a long lens, little depth): poses may be wrong too

refine:                 # iterative refinement: multi-view track refinement + bundle/topology adjustment
  iterations: 2         # 0: the coarse model only
  ckpt: null            # refiner checkpoint (train.py or exported); null: the shipped dfsfm/models/weights/refiner_disk.pt
  device: auto          # auto (cuda when available) | cpu | cuda[:N]
  max_views: 16         # longer tracks are split into segments sharing the reference view
  reference: median     # reference view by scale depth/focal: median | smallest | largest | random
  ba_ta_rounds: 5       # bundle adjustment / topology adjustment alternations per iteration
  max_error: 3.0        # epsilon (px): topology adjustment's complete / merge / filter threshold
  min_tri_angle: 1.5    # degrees: points seen under a smaller angle are filtered
  max_sigma_ratio: 2.0  # a refined observation whose heatmap sigma exceeds this x the iteration's median (and
                        # max_error) leaves its track before bundle adjustment (uncertainty.h5 keeps it); 0: off.
                        # Development scenes' mean AUC@1/3/5 56.4/85.0/90.9 (off) -> 57.8/85.4/91.2 (docs/hard-scenes.md)
  max_explained_drop: 0.1  # an iteration after which the model explains this share of its verified pairs fewer
                          # (and one at least; checks.pair_*: the final check's test) is undone and refinement
                          # stops: thin models (few points, wide baselines) can slide off their pairs. 1: off
  ba_loss_scale: 0.5     # px: scale of the Cauchy loss in the iterations' bundle adjustments. Refined tracks lie a few
                        # tenths of a pixel off, and COLMAP's 1 px lets their 1-3 px tail pull the poses: development
                        # scenes' mean AUC@1/3/5 58.8/85.7/91.3 -> 60.5/86.4/91.7, hard benchmark (8 scenes)
                        # 33.0/56.9/66.9 -> 42.1/62.7/71.6 (docs/hard-scenes.md)
  retriangulate: true   # after each iteration but the last, the verified matches that no track holds are triangulated
                        # with the adjusted poses (two-view tracks too), adjusted, filtered at max_error and refined by
                        # the next iteration: development scenes' mean AUC@1/3/5 60.5/86.4/91.7 -> 62.9/87.1/92.2, hard
                        # benchmark 34.0/56.5/65.8 -> 40.0/61.9/71.4 (docs/hard-scenes.md). false: only completion / merging
  ba_max_iterations: 100
  ba_function_tolerance: 1.0e-6  # BA stops when an iteration lowers the cost by less than this fraction (0: COLMAP's, all ba_max_iterations)
  max_edge: 1024        # refiner features at most this many pixels on the longest side (0: full size)
  chunk_observations: 16384  # observations refined per chunk (the feature maps of their images are held at once)
  feature_memory_mb: 4096   # the refiner's feature maps kept in memory (float16) for later chunks and iterations;
                            # with the store also the images a chunk takes (what fits here): it bounds what is resident
  feature_store: true       # every map also on disk under the match cache (<match cache>/refiner_features/, ~190 MB
                            # per image at max_edge 1024), read back memory-mapped: each image's features computed
                            # once per run whatever feature_memory_mb, and reused by reruns and eval.py's methods
  precision: auto       # the refiner's image features: auto (mixed on a CPU with AMX / AVX-512 BF16, else float32) | float32 |
                        # mixed (DISK's last, full-resolution layer in bfloat16: its features ~2x faster there, within ~0.35 %) |
                        # bfloat16 (the whole U-Net under autocast: faster again, 0.001-0.008 px less accurate on real tracks)
  batch_tracks: 128     # track segments per refiner forward pass (memory: ~3 MB per segment of 16 views)
  refiner: learned      # learned (refine.ckpt) | ncc (classical patch alignment, refine.ncc) | none (bundle / topology adjustment only; also false)
  ncc: {template: 15, radius: 7}   # refine.refiner=ncc: the reference's template x template grey patch over each query's +-radius px
  # ablations
  transformer: true     # false: correlate the backbone features directly
  search: null          # reference-location search w (null: the checkpoint's: 1, none, for the shipped one; 7: the paper's)
  topology: true        # false: no track completion / merging (outlier filtering stays)
  # refine an existing COLMAP model (e.g. from SIFT) of the images instead of building one
  input_model: null
  database: null        # its COLMAP database (for topology adjustment)

demo:                   # the scene used when images=null
  out: outputs/demo_scene
  seed: 0
  num_views: 8
  width: 640
  height: 480
  orbit_arc_deg: 100.0
  texture: textured

hydra:
  run:
    dir: ${output}
  output_subdir: null   # the run's config is <output>/config.yaml, written under the folder's lock
  job:
    chdir: false
