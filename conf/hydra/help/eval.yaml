# `python eval.py --help` (selected in conf/eval.yaml: override hydra/help: eval). One screen: at most
# 45 lines of at most 100 columns; every option and example here is checked by tests/test_help.py.
app_name: eval.py
header: |
  eval.py - the benchmark: Structure from Motion on every scene / bag of a dataset, per method.
    Runs the sfm.py pipeline for each method (a named set of sfm.py overrides) on each scene and
    prints a table of pose AUC, registered images, focal error, triangulation accuracy /
    completeness and times; results.json, a CSV and report.html go to the output folder.
    Finished runs are kept and reused. task=tracks and task=perf run the other benchmarks.
footer: |-
  Full config: conf/eval.yaml (it includes conf/sfm.yaml), conf/eval/dataset/, conf/eval/methods/,
  conf/experiment/; python eval.py --cfg job [overrides] prints the composed config.
  More in the README: "Evaluate and sweep".
template: |-
  ${hydra.help.header}
  Usage: python eval.py [dataset=NAME] [methods=NAME] [experiment=NAME] [overrides]
         python eval.py -m quantization.r=8,4 [overrides]     a sweep (Hydra multirun)

  What to run
    dataset=eth3d|hard|imc|scene_folder|synthetic|texture_poor   the scenes (default synthetic)
    dataset.root=PATH        the data folder of eth3d, imc, scene_folder, texture_poor
    dataset.scenes=[a,b]     only these scenes of the dataset
    methods=default|baselines|coarse_stage|quantization|hard   the rows (conf/eval/methods/)
    experiment=baselines|coarse_stage|quantization|hard_scenes|ablation_refinement   presets
    task=sfm|tracks|perf     SfM; the refiner on ground-truth tracks; timings against COLMAP SIFT
    benchmark.only=NAME      run this scene / bag alone (or a list: [a,b])
  Where results go
    output=DIR               the report folder (default outputs/eval/<dataset>)
    benchmark.runs_dir=DIR   the SfM runs, reused by later reports (default outputs/eval/runs)
    match_cache=DIR          one match cache for every method: the matches are computed once
  Other benchmarks
    tracks.ckpt=PATH         task=tracks: the refiner checkpoint (default: the shipped one)
    perf.scenes=[DIR]        task=perf: scene folders timed besides the synthetic series
    experiment=perf_highres  task=perf on 25 rendered 6 MP views (3072x2048) beside COLMAP SIFT
  SfM options
    Every sfm.py option (matcher=sift, quantization.r=4, refine.iterations=0, ...: see
    sfm.py --help) applies to all methods; a method's own overrides win for the keys they set.

  Examples
    python eval.py
    python eval.py experiment=baselines dataset=scene_folder dataset.root=../shared/data
    python eval.py -m quantization.r=8,4 match_cache=outputs/eval/match_cache

  ${hydra.help.footer}
