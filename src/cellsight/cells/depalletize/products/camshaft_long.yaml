# Camshaft product for the depalletizing cell (millimetres, degrees). See cells/depalletize/product.py.
# long: the simulator's "long" length class (sim/scenes/pallet.py).
name: camshaft_long
kind: camshaft
length_mm: [700, 800]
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
