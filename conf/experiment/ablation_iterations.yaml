# @package _global_
# Paper ablation (2): refinement iterations 0-3 on ETH3D (triangulation metrics).
#   python eval.py experiment=ablation_iterations dataset.root=/path/to/eth3d
defaults:
  - override /dataset: eth3d
  - override /methods: ablation_iterations
output: outputs/eval/ablation_iterations/${dataset.name}
