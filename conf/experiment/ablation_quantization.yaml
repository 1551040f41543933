# @package _global_
# Paper ablation (1), quantization ratio: ETH3D triangulation accuracy / completeness at r = 8, 4, 2
# (each refined twice).
#   python eval.py experiment=ablation_quantization dataset.root=/path/to/eth3d
#   python eval.py experiment=ablation_quantization dataset=synthetic   # same rows, synthetic scenes
defaults:
  - override /dataset: eth3d
  - override /methods: ablation_quantization
output: outputs/eval/ablation_quantization/${dataset.name}
