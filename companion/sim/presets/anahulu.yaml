# 'Anahulu River: calm river 20-40 m wide with dense vegetated banks on both sides (paper Table:
# 1.1 km, 16 min, 1.2 m/s, mean 7.5 m / max 16 m). Glassy water: specular mirror images of the banks.
duration_s: 960
origin: {lat_deg: 21.5930, lon_deg: -158.1000}
map: {kind: river}
route: {length_m: 1100, speed_mps: 1.2, mean_shore_distance_m: 7.5, max_shore_distance_m: 16, min_shore_distance_m: 3.5}
waves:
  systems:
    - {hs_m: 0.04, tp_s: 1.2, direction_deg: 0, spread_deg: 60}
terrain:
  shores:
    - {name: bank, fraction: 0.8, slope: 0.35, height_m: 1.8, seafloor_slope: 0.25, vegetation_start_m: -3.5, tree_height_m: 14.0, canopy_clearance_m: 1.2}
    - {name: rock, fraction: 0.2, slope: 2.0, height_m: 2.5, seafloor_slope: 0.5, vegetation_start_m: 1.0, tree_height_m: 10.0}
  shore_scale_m: 120
  max_depth_m: 3.0
  canopy_gap_fraction: 0.08
  inland_relief_m: 4.0
motion: {roll_std_deg: 0.5, pitch_std_deg: 0.4, yaw_wave_std_deg: 0.3, yaw_hunt_amplitude_deg: 3.0, yaw_hunt_period_s: 18}
lidar: {crest_return_prob: 0.0, surf_width_m: 0.0, wake_return_prob: 0.4, specular: true, specular_return_prob: 0.5}
