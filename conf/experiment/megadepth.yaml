# @package _global_
# The paper's recipe: MegaDepth track bags, batch 8, multi-GPU DDP, DISK backbone (for S2DNet).
defaults:
  - override /data: megadepth
  - override /trainer: ddp
model:
  net:
    backbone: disk
