# @package _global_
# The hard-scene benchmark: texture-poor rings, a shiny object, a long lens, few views and
# decentred principal points (conf/eval/dataset/hard.yaml), dfsfm beside COLMAP + SIFT, SIFT with
# the global mapper and ALIKED + LightGlue, unknown intrinsics:
#   python eval.py experiment=hard_scenes
defaults:
  - override /dataset: hard
  - override /methods: hard
output: outputs/eval/hard_scenes
