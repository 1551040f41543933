# @package _global_
# Paper ablation (3)-(4): refinement designs (no refiner / transformer / search / topology
# adjustment, views per segment, reference-view strategy) on ETH3D (triangulation metrics).
#   python eval.py experiment=ablation_refinement dataset.root=/path/to/eth3d
#   python eval.py experiment=ablation_refinement dataset=synthetic   # same rows, synthetic scenes
defaults:
  - override /dataset: eth3d
  - override /methods: ablation_refinement
output: outputs/eval/ablation_refinement/${dataset.name}
