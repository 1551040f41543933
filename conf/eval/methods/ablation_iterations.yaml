# Tab. (2) of the paper's ablation (number of refinement iterations). Only the "No refine." row
# exists today; add `iter1: [refine.iterations=1]` ... `iter3: [refine.iterations=3]` with refinement.
no_refine: [refine.iterations=0]
