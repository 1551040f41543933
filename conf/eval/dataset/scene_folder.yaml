# Scene folders (images/, poses/, optional intrins/): dataset.root=PATH is a scene folder or a
# folder of them, e.g. dataset.root=../shared/data dataset.scenes=[temple_sparse,mobilebrick,lund_door]
name: scene_folder
type: scene_folder
root: ???
scenes: null             # names of the scene folders to use (null: every one under root)
bags:
  lists: null            # relative to each scene folder: a file (one bag per line, names separated by
                         # spaces) or a folder of .txt files (one bag each, one image per line)
  sizes: []              # without lists: sample bags of these sizes (IMC-style, seeded); []: whole scene
  per_size: 3            # bags per size (with lists: the first per_size of each size)
  seed: 0
triangulation:
  gt_ply: null           # a GT cloud inside each scene folder, e.g. gt_points.ply
  thresholds: []
  relative: false
  max_gt_points: null
