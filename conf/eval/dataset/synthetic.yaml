# The embedded default benchmark: textured and texture-poor synthetic scenes (same geometry),
# generated once into cache_dir (a rerun with the same options reuses them).
name: synthetic
type: synthetic
cache_dir: outputs/eval_scenes
scenes:                  # name -> options of dfsfm.data.synthetic.SyntheticConfig
  textured:
    seed: 0
    num_views: 8
    width: 640
    height: 480
    orbit_arc_deg: 100.0
    texture: textured
  texture_poor:
    seed: 0
    num_views: 8
    width: 640
    height: 480
    orbit_arc_deg: 100.0
    texture: texture_poor
bags: null               # {lists, sizes, per_size, seed}: see scene_folder.yaml
triangulation:
  thresholds: [0.002, 0.005, 0.01]   # fractions of the GT cloud's bounding-box diagonal
  relative: true
  max_gt_points: null
