# Tab. (2) of the paper's ablation: the number of refinement iterations (0: the coarse model).
# Every run also records its earlier iterations (per-iteration table and auc_vs_iteration.png).
iter0: [refine.iterations=0]
iter1: [refine.iterations=1]
iter2: [refine.iterations=2]
iter3: [refine.iterations=3]
