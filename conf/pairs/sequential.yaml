# Each image with the next `window` images in natural name order (img2 < img10).
_target_: dfsfm.sfm.pairs.SequentialPairs
window: 5
loop_closure: false   # true: the order wraps around (closed loops, turntables)
