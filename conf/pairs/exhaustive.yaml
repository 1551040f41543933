# All n(n-1)/2 pairs. Call: selector(names, image_loader) -> [(name_i, name_j), ...]
_target_: dfsfm.sfm.pairs.ExhaustivePairs
