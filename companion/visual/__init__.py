"""The visual hierarchy estimator: camera shoreline points + IMU -> map pose, no LiDAR."""
