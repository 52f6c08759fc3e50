# Kane'ohe Bay in beam seas (independent recordings: roll std 2.6 deg made the water-plane mode's yaw
# drift): a 0.8 m sea on the beam and a boat that rolls 5 deg std, 1.5 deg in pitch.
base: kaneohe
waves:
  systems:
    - {hs_m: 0.8, tp_s: 4.5, direction_deg: 10, spread_deg: 25}
motion: {roll_std_deg: 5.0, pitch_std_deg: 1.5}
