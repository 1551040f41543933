# python eval.py [dataset=NAME] [methods=NAME] [experiment=NAME] [sfm overrides] ; -m for sweeps
# Runs run_sfm on every scene / bag of a benchmark for every method and reports pose AUC,
# registration, triangulation accuracy / completeness and run times (see dfsfm/eval/benchmark.py).
# Every sfm option (conf/sfm.yaml: matcher=, quantization.r=, camera.*, ...) applies to all methods;
# a method's own overrides (conf/eval/methods/) win for the keys they set.
defaults:
  - sfm                    # the SfM options of every run
  - dataset: synthetic     # conf/eval/dataset/ (found through hydra.searchpath below)
  - methods: default       # conf/eval/methods/: named override sets, one table row each
  - _self_
  - optional experiment: null   # conf/experiment/ (e.g. experiment=ablation_quantization)
  - override hydra/help: eval   # python eval.py --help: conf/hydra/help/eval.yaml

task: sfm                # sfm: the SfM benchmark; tracks: a refiner on real ground-truth tracks and synthetic track bags; perf: timings
output: outputs/eval/${dataset.name}   # report folder (in a multirun: each job's own folder)
report: true                    # <output>/report.html (each run also writes its own; report=false: none)

benchmark:
  runs_dir: outputs/eval/runs   # SfM runs, shared by reports and sweep jobs: <dataset>/<scene>/<bag>/<method>-<key>/
  auc_thresholds: [1, 3, 5, 10, 20]   # degrees
  only: null                    # a scene / bag id (or list) to run alone, e.g. to split scenes over launcher jobs
  plots: true                   # auc_vs_threshold.png (matplotlib, Agg backend)
  pair_recall: []               # retrieval top_k values, e.g. [10, 20]: the share of the pairs each final model
                                # uses that retrieval pairs would keep (summary.md; for runs with exhaustive pairs)

hydra:
  searchpath:
    - file://${dfsfm_conf_dir:}/eval    # conf/eval/{dataset,methods} as groups dataset=, methods=
  run:
    dir: ${output}
  sweep:
    dir: ${output}/multirun
    subdir: ${hydra.job.num}
  job:
    chdir: false

perf:                    # task=perf (dfsfm/eval/perf.py): dfsfm and COLMAP SIFT side by side, every run cold
  output: null           # null: <output>/perf (perf.csv, perf.md, perf.json, perf.png, runs/)
  cache_dir: outputs/perf_scenes   # the synthetic series, generated once
  synthetic:             # the scaling series: one synthetic scene per view count
    views: [10, 20, 40, 80]
    pairs: [exhaustive, sequential]
    options: {seed: 0, width: 640, height: 480, orbit_arc_deg: 360.0, texture: textured}
  rendered: {}           # further rendered scenes, name -> generator options (dfsfm.data.synthetic), exhaustive pairs,
                         # e.g. {highres25: {num_views: 25, width: 3072, height: 2048}} (experiment=perf_highres)
  scenes: []             # scene folders too, e.g. [../shared/data/lund_door, ../shared/data/mobilebrick]
  repeats: 1             # runs per scene and method; the table gives medians
  resume: false          # true: keep the rows of runs finished before with the same config (a long series split over several calls)
  methods:               # name -> overrides; ratios are the first method's time over the last's
    dfsfm: []
    sift: [matcher=sift, refine.iterations=0]

tracks:                  # task=tracks (dfsfm/eval/tracks.py)
  ckpt: null             # a checkpoint written by train.py (or exported); null: the shipped one
  transformer: true      # false: correlate the backbone features directly (ablation; synthetic bags)
  real:                  # real ground-truth tracks: SIFT triangulated with the known poses held fixed
    enabled: true
    scenes:              # calibrated scene folders (or dataset=scene_folder dataset.root=... dataset.scenes=[...])
      - ../shared/data/temple_sparse
      - ../shared/data/mobilebrick
      - ../shared/data/lund_door
      - ../shared/data/entry_p10
    skip_missing: true   # leave out listed folders that do not exist
    max_edge: 1024       # images at most this size; errors are in these pixels
    min_views: 3
    max_error: 0.7       # px: every observation of a ground-truth track reprojects within this
    max_tracks: 2000     # per scene (null: all)
    perturbation: 4.0    # +-P px per axis (4: the largest per-axis error of r = 8 quantization)
    seed: 0
    max_views: 16        # track segments, as refine.max_views
    protocols: [reference_fixed, all_perturbed]
    rows: [input, ncc, refiner, refiner_search, refiner_no_transformer]
    search: 7            # the refiner_search row's reference search w (the refiner row: 1, the reference stays)
    ncc: {template: 15, radius: 7}
    precision: auto      # the learned refiner's image features, as refine.precision
    cache_dir: outputs/real_tracks_cache
  synthetic: true        # also the synthetic track bags below
  seeds: [300]           # synthetic scene seeds (never used in training: train uses 100.., val 200..)
  variants: [textured, texture_poor]
  seed: 0                # bag sampling and perturbation
  bags_per_scene: 20
  max_tracks: 256
  perturbation: 7.0
  max_edge: 840
  root: outputs/eval_track_scenes
  scene:
    num_views: 10
    width: 480
    height: 360
    orbit_arc_deg: 180.0
