# LoFTR (kornia). No weights ship with any installed package and nothing is downloaded:
# set matcher.weights to a local checkpoint (e.g. loftr_outdoor.ckpt, {"state_dict": ...}).
_target_: dfsfm.sfm.matchers.LoFTRMatcher
name: loftr
device: cpu
weights: null            # path to a local LoFTR checkpoint (required)
resize_max: 640          # longest edge of the network input (sides multiples of 8)
min_score: 0.2           # coarse dual-softmax threshold (LoFTR's match_coarse.thr)
coarse_only: false       # true: coarse 1/8-grid matches only (paper Sec. 3.1)
temp_bug_fix: false      # true for the indoor_new checkpoint
batch_size: 2
