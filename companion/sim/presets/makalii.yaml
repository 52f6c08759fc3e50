# Makali'i Point: exposed open-water coast with headlands (paper Table: 2.3 km, 18 min, 2.2 m/s,
# mean 25 m / max 48 m from shore). Swell plus wind sea, Hs about 1.0 m.
duration_s: 1080
origin: {lat_deg: 21.6400, lon_deg: -158.0620}
map: {kind: coast}
route: {length_m: 2300, speed_mps: 2.2, mean_shore_distance_m: 25, max_shore_distance_m: 48, min_shore_distance_m: 10}
waves:
  systems:
    - {hs_m: 0.9, tp_s: 10.0, direction_deg: 80, spread_deg: 15}   # swell running onto the shore (north)
    - {hs_m: 0.45, tp_s: 4.5, direction_deg: 40, spread_deg: 35}   # trade-wind sea
motion: {roll_std_deg: 3.5, pitch_std_deg: 2.5, yaw_wave_std_deg: 1.5, yaw_hunt_amplitude_deg: 2.5}
lidar: {crest_return_prob: 0.08, surf_width_m: 6.0, surf_return_prob: 0.35}
