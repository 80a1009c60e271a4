# Camshaft product for the depalletizing cell (millimetres, degrees). See cells/depalletize/product.py.
# any: all three of the simulator's length classes (sim/scenes/pallet.py); the default when no product is given.
name: camshaft_any
kind: camshaft
length_mm: [500, 800]
diameter_mm: [42, 45]     # the paper's section diameter
lobes: 8
head_diameter_mm: 64
tolerances:
  radius_rel: 0.25
  length_mm: 40
  straightness_mm: 4.0
  max_tilt_deg: 15
  min_arc_share: 0.7
  min_inlier_share: 0.6
  min_points: 150
