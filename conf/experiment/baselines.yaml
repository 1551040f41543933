# @package _global_
# The comparison table: sift, aliked_lightglue and detector-free coarse and refined on the same scenes / bags.
#   python eval.py experiment=baselines dataset=scene_folder dataset.root=../shared/data \
#     'dataset.scenes=[temple_sparse,mobilebrick,lund_door]'
defaults:
  - override /methods: baselines
output: outputs/eval/baselines/${dataset.name}
