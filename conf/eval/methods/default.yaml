# One row: the detector-free pipeline with the default matcher and refiner (conf/sfm.yaml); its
# coarse model is iteration 0 of the per-iteration table (with refine.iterations=0 on the command
# line the row is the coarse model).
# Each entry: name -> list of overrides applied on top of the sfm options (group=option, key=value).
dfsfm: []
