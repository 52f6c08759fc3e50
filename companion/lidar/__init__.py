"""Coastal-KISS: the LiDAR coastline estimator (water plane, simulated satellite view, 2-D registration,
KISS-ICP odometry, fixed-lag smoother)."""
