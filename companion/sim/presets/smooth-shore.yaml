# A long, smooth, vegetated shore (independent recordings: a sheltered bay's canopy wall, the boat
# 37-42 m off it): 10 minutes along a nearly straight bank whose trees overhang the water by 2-4 m,
# no gaps in the canopy, no relief behind it, and a boat whose speed wanders by 15 % (throttle,
# current). The odometry has nothing to hold on to along the shore,
# nor has the registration; the map is the vector waterline a user would have.
base: kaneohe
duration_s: 600
map: {kind: straight, edge: waterline}
route: {length_m: 1100, speed_mps: 1.8, mean_shore_distance_m: 40, max_shore_distance_m: 46, min_shore_distance_m: 34}
terrain:
  shores:
    - {name: bank, fraction: 1.0, slope: 0.3, height_m: 1.5, seafloor_slope: 0.08, vegetation_start_m: -3.0, tree_height_m: 9.0, canopy_clearance_m: 1.0}
  canopy_gap_fraction: 0.0
  inland_relief_m: 0.0
motion: {surge_fraction: 0.15}
