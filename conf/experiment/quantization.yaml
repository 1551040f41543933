# @package _global_
# The quantization grid with refinement (conf/eval/methods/quantization.yaml) on the development
# scene folders, unknown intrinsics:
#   python eval.py experiment=quantization dataset.root=../shared/data 'dataset.scenes=[temple_sparse,mobilebrick,lund_door,entry_p10]'
#   python eval.py experiment=quantization dataset=hard     # the same rows on the hard-scene benchmark
defaults:
  - override /dataset: scene_folder
  - override /methods: quantization
output: outputs/eval/quantization/${dataset.name}
