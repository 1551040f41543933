# EfficientLoFTR (efficientloftr-inference 0.1.1). Local checkpoint only (eloftr_outdoor.ckpt).
_target_: dfsfm.sfm.matchers.EfficientLoFTRMatcher
name: eloftr
device: cpu
weights: null            # path to a local EfficientLoFTR checkpoint (required)
resize_max: 640          # longest edge of the network input (sides multiples of 32)
min_score: 0.2           # coarse dual-softmax threshold (match_coarse.thr)
coarse_only: false       # true: coarse 1/8-grid matches only, the fine stage is skipped
reparameterize: true     # fuse the RepVGG branches after loading (faster, same output)
batch_size: 2
