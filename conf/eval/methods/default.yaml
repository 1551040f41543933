# One row: the detector-free pipeline with the default matcher (conf/sfm.yaml).
# Each entry: name -> list of overrides applied on top of the sfm options (group=option, key=value).
dfsfm_coarse: [refine.iterations=0]
