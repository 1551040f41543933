# Tab. (3)-(4) of the paper's ablation: the refinement's design, each refined twice.
full: []
no_refiner: [refine.refiner=false]          # bundle / topology adjustment on the quantized keypoints only
no_transformer: [refine.transformer=false]  # correlate the backbone features directly
no_search: [refine.search=1]                # no reference-location search (w = 1)
search7: [refine.search=7]                  # the paper's 7x7 reference-location search (the shipped refiner has none)
no_topology: [refine.topology=false]        # no track completion or merging
views2: [refine.max_views=2]
views4: [refine.max_views=4]
views8: [refine.max_views=8]
ref_smallest: [refine.reference=smallest]
ref_largest: [refine.reference=largest]
ref_random: [refine.reference=random]
