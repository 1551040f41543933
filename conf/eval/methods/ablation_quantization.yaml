# Tab. (1) of the paper's ablation (quantization ratio r = 8, 4, 2). The paper's rows are refined
# twice; until refinement lands these are the coarse models (refine.iterations=0) at each r.
r8: [quantization.r=8, refine.iterations=0]
r4: [quantization.r=4, refine.iterations=0]
r2: [quantization.r=2, refine.iterations=0]
