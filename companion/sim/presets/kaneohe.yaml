# Kane'ohe Bay: sheltered bay, shore on one side (paper Table: 1.5 km, 15 min, 1.8 m/s,
# mean 41 m / max 67 m). Short wind chop, Hs about 0.3 m; mangrove-like banks overhang the water.
duration_s: 900
origin: {lat_deg: 21.4550, lon_deg: -157.8050}
map: {kind: bay}
route: {length_m: 1500, speed_mps: 1.8, mean_shore_distance_m: 41, max_shore_distance_m: 67, min_shore_distance_m: 15}
waves:
  systems:
    - {hs_m: 0.3, tp_s: 3.5, direction_deg: 100, spread_deg: 30}
terrain:
  shores:
    - {name: sand, fraction: 0.45, slope: 0.07, height_m: 2.5, vegetation_start_m: 15.0, tree_height_m: 12.0}
    - {name: bank, fraction: 0.35, slope: 0.3, height_m: 1.5, seafloor_slope: 0.08, vegetation_start_m: -4.0, tree_height_m: 8.0, canopy_clearance_m: 1.0}
    - {name: rock, fraction: 0.2, slope: 0.6, height_m: 4.0, seafloor_slope: 0.15, vegetation_start_m: -2.0, tree_height_m: 10.0}
  max_depth_m: 6.0
motion: {roll_std_deg: 1.2, pitch_std_deg: 1.0, yaw_wave_std_deg: 0.8, yaw_hunt_amplitude_deg: 2.0}
lidar: {crest_return_prob: 0.02, surf_width_m: 1.5, surf_return_prob: 0.15}
