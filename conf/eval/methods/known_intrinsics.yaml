# What unknown intrinsics cost: dfsfm with the cameras' focal length and principal point guessed
# (the default, the row named dfsfm so that it shares the default runs) and given
# (camera.known_intrinsics=true: the scene folders' intrins/, held fixed).
dfsfm: []
dfsfm_known_intrinsics: [camera.known_intrinsics=true]
