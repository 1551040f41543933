# @package _global_
# Paper ablation (2), "No refine." row: the coarse model on ETH3D (triangulation metrics).
#   python eval.py experiment=ablation_coarse_only dataset.root=/path/to/eth3d
defaults:
  - override /dataset: eth3d
  - override /methods: ablation_iterations
output: outputs/eval/ablation_coarse_only/${dataset.name}
