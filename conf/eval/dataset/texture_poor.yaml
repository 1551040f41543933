# The paper's texture-poor SfM dataset: scene folders (images/, intrins/, poses/), bags of 5/10/20.
defaults:
  - scene_folder
  - _self_
name: texture_poor
bags:
  lists: null            # e.g. bags/ when the scene folders ship bag files
  sizes: [5, 10, 20]
  per_size: 3
  seed: 0
