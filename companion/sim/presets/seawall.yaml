# A straight seawall (a promenade, a quay face): 10 minutes along a vertical 2.5 m wall 30 m off,
# nothing on top of it or behind it that the LiDAR can hold on to, the map its own face. Along the
# wall neither the odometry nor the registration sees any motion at all: the pure degenerate case.
base: kaneohe
duration_s: 600
map: {kind: straight, edge: waterline}
route: {length_m: 1100, speed_mps: 1.8, mean_shore_distance_m: 30, max_shore_distance_m: 35, min_shore_distance_m: 25}
terrain:
  shores:
    - {name: cliff, fraction: 1.0, slope: 20.0, height_m: 2.5, seafloor_slope: 1.0, vegetation_start_m: 60.0, tree_height_m: 0.0}
  canopy_gap_fraction: 0.0
  inland_relief_m: 0.0
motion: {surge_fraction: 0.15}
