# @package _global_
# The coarse stage on real photos (mapper x match filters, and the refined default) on the
# development scenes:
#   python eval.py experiment=coarse_stage dataset=scene_folder dataset.root=../shared/data \
#     'dataset.scenes=[temple_sparse,mobilebrick,lund_door]'
defaults:
  - override /methods: coarse_stage
output: outputs/eval/coarse_stage/${dataset.name}
