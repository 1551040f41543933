# Tab. (1) of the paper's ablation: the quantization ratio r = 8, 4, 2, each refined twice.
r8: [quantization.r=8]
r4: [quantization.r=4]
r2: [quantization.r=2]
