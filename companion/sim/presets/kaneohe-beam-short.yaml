# kaneohe-beam, 180 s: the yaw-drift check (roll std >= 4 deg for 3 minutes).
base: kaneohe-beam
duration_s: 180
