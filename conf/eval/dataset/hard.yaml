# The hard-scene benchmark (python eval.py experiment=hard_scenes): synthetic scenes with exact
# ground truth of the kinds detector-free SfM exists for, and a textured one as the no-regression
# row; generated once into cache_dir. Unknown intrinsics throughout (camera.known_intrinsics=false).
# benchmark.only=NAME (or a list) runs some of them; more seeds: add scenes with the same options.
name: hard
type: synthetic
cache_dir: outputs/hard_scenes
scenes:
  # low-textured objects on a low-textured plane, captured all around (the paper's own dataset design), 22.5 deg
  # apart: uniform paint with a faint fine grain (+-4 %), which keypoint detectors' contrast thresholds miss
  low_texture_ring_s0: &low {seed: 0, num_views: 16, width: 640, height: 480, orbit_arc_deg: 360.0,
                             texture: texture_poor, grain: 0.08, background: sky}
  low_texture_ring_s1: {<<: *low, seed: 1}
  low_texture_ring_s2: {<<: *low, seed: 2}
  low_texture_ring_s3: {<<: *low, seed: 3}
  low_texture_ring_s4: {<<: *low, seed: 4}
  low_texture_ring_s5: {<<: *low, seed: 5}
  low_texture_ring_s6: {<<: *low, seed: 6}
  low_texture_ring_s7: {<<: *low, seed: 7}
  low_texture_ring_s8: {<<: *low, seed: 8}
  low_texture_ring_s9: {<<: *low, seed: 9}
  # texture-less: the same without the grain, only edges and shading to match (no method registers a third of
  # the views; 10 views, 36 deg apart: no method built a model of seed 0)
  texture_poor_ring_s0: &ring {seed: 0, num_views: 16, width: 640, height: 480, orbit_arc_deg: 360.0,
                               texture: texture_poor, background: sky}
  texture_poor_ring_s1: {<<: *ring, seed: 1}
  texture_poor_ring_s2: {<<: *ring, seed: 2}
  # shiny objects: a white Blinn-Phong highlight that moves with the camera, on low-textured surfaces
  shiny: {seed: 0, num_views: 10, width: 640, height: 480, orbit_arc_deg: 180.0, texture: texture_poor,
          grain: 0.08, background: sky, specular: 0.7, shininess: 30.0}
  # a long lens: focal 10 x the image width (5.7 deg), 5 views over 12 deg of orbit from 40 m
  long_lens: {seed: 0, num_views: 5, width: 640, height: 480, fov_deg: 5.7, orbit_radius: 40.0,
              object_spread: 1.5, orbit_arc_deg: 12.0, texture: textured}
  # few views: 4 views, 40 deg apart
  few_views: {seed: 0, num_views: 4, width: 640, height: 480, orbit_arc_deg: 120.0, texture: textured}
  # decentred principal points (a crop of a larger image): 12 / -8 px and 6 / 4 px off on 640x480
  decentred: {seed: 0, num_views: 8, width: 640, height: 480, orbit_arc_deg: 100.0, texture: textured,
              principal_dx: 12.0, principal_dy: -8.0}
  decentred_small: {seed: 1, num_views: 8, width: 640, height: 480, orbit_arc_deg: 100.0, texture: textured,
                    principal_dx: 6.0, principal_dy: 4.0}
  # no regression: the embedded textured scene
  textured: {seed: 0, num_views: 8, width: 640, height: 480, orbit_arc_deg: 100.0, texture: textured}
bags: null
triangulation:
  thresholds: []
  relative: true
  max_gt_points: null
