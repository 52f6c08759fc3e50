# coastal-companion configuration. Validated at start-up (`companion config check config.yaml`
# prints it with every default filled in); unknown keys are errors. Units are in the key names or
# the comments; extrinsics are T_vehicle_sensor: the sensor's pose in the vehicle frame
# (x forward, y left, z up, origin on the waterline under the IMU), translation [m] then
# roll/pitch/yaw [deg] (R = Rz(yaw) Ry(pitch) Rx(roll)).

# WGS84 origin of the local ENU map frame every estimate is expressed in.
origin:
  lat_deg: 21.5975
  lon_deg: -158.104
  alt_m: 0.0

# Coastline map (maps/README.md): a GeoTIFF land raster (water 0, land 1, <= 1 m/px) or GeoJSON /
# shapefile land polygons. null = the map of the simulated mission (demo, --sim).
map:
  path: null
  resolution_m: 1.0            # grid used when rasterising vector maps
  registration_window_m: 200.0 # side of the map window registrations search in

sensors:
  lidar:                       # Ouster OS1
    enabled: true
    hostname: os-122201000000.local
    udp_port_lidar: 7502
    udp_port_imu: 7503
    metadata: null             # sensor metadata JSON; null = fetch it from the sensor
    lidar_mode: 1024x10
    timestamp_mode: TIME_FROM_PTP_1588
    T_vehicle_sensor: {xyz_m: [0.0, 0.0, 1.6], rpy_deg: [0.0, 0.0, 0.0]}
  imu:                         # SBG Ellipse over a serial port (sbgECom binary protocol)
    enabled: true
    port: /dev/ttyUSB0
    baud: 921600
    configure_outputs: false   # leave the unit's output configuration as it is
    imu_rate_hz: 200.0
    T_vehicle_sensor: {xyz_m: [0.0, 0.0, 0.5], rpy_deg: [180.0, 0.0, 0.0]}  # FRD unit, upright
  cameras: []                  # e.g. - {name: cam0, device: /dev/video0, camchain: camchain.yaml}

estimator:
  primary: auto                # coastal-kiss with a LiDAR, else visual (cameras only) | coastal-kiss | visual
  fallback: auto               # visual behind coastal-kiss with cameras, else none | coastal-kiss | visual | none
  handover_s: 0.5              # the active estimator untrusted this long: the other one takes over
  recover_s: 5.0               # the primary, healthy again this long, takes over back from the fallback
  coastal_kiss:                # LiDAR estimator; every stage's parameters: `companion config check`
    mode: coastal-kiss         # kiss-icp (odometry only) | water-plane | coastal-kiss (full)
    pose_factor_every: 10      # scans between full SE(3) coastal pose factors (water plane + map)
    velocity_imu: true         # velocity filtered with the IMU's accelerometer (else a line through 3 s)
    odometry:                  # KISS-ICP
      min_range_m: 5.0         # drops the wake and hull returns, which move with the boat
      max_range_m: 120.0
      voxel_size_m: 2.0        # larger = cheaper and coarser (1.5 m: twice the CPU, same accuracy)
      max_points_per_voxel: 5  # map points per voxel (KISS-ICP's 20: twice the CPU on a river, same accuracy)
      max_points: 40000        # a denser scan (a river: ~90k returns) is thinned to every n-th beam and column
      deskew: false            # KISS-ICP's own deskew oscillates with a distant, one-sided shore
      gyro_prediction: true    # the IMU's gyro predicts KISS-ICP's rotation between sweeps (fast turns)
      max_speed_mps: 10.0      # the boat's top speed: a faster predicted step is a registration gone wrong
      prediction_window: 10    # sweeps whose mean velocity predicts the next (1 = stock KISS-ICP's last step)
    level_sigmas: [0.05, 0.05, 0.5]  # roll, pitch [rad], z [m] of a registration without a water plane
    vertical_reference:        # the IMU's own roll/pitch (SBG EKF) levels the satellite view (beaches: 0.1 deg = 1 m at 50 m)
      enabled: false           # true in a long swell (makalii 1.20 -> 1.06 m); in chop the water plane levels better (kaneohe 0.45 vs 0.92 m)
    water_plane:
      half_step_correction: true  # first returns lowered by half their beam step (a shore on one side tilted the plane 0.13 deg)
    shore_offset:              # cross-shore offset, map edge to the shoreline seen, estimated against the odometry
      prior_sigma_m: 0.0       # 0: off (the map's edge as drawn); ~3 for a map known to be drawn off the water's edge
    satellite_view:
      wake_rear_radius_m: 25.0 # returns closer than this astern are wake, not shore
      ramp_max_shift_m: 12.0   # a first hit on a flat beach moves down its ramp to the waterline (0: off)
    smoother:
      lag_s: 3.0               # fixed-lag window of the GTSAM smoother

vision:
  segmenter:
    backend: cnn               # cnn (shipped ONNX model, one core) | cpu (no weights) | grounded-sam2 (models extra)
    cnn:
      model_path: null         # null: the shipped model; or an ONNX file `companion train-seg` wrote
      threads: 1               # ONNX Runtime threads
      flip_average: true       # average with the mirrored image: val mIoU +0.005, 15 % slower
    grounded_sam2:             # local save_pretrained() directories; nothing is ever downloaded
      grounding_dino_dir: null
      sam2_dir: null
      device: auto             # auto | cpu | cuda
      frame_stride: 4          # process one frame in four of a 15 Hz stream
      reinit_every: 100        # processed frames between Grounding DINO re-initialisations

mavlink:
  endpoint: udpout:127.0.0.1:14550   # serial:/dev/ttyAMA0:921600 | udpout:HOST:PORT | tcp:HOST:PORT
  source_system: 1
  source_component: 197        # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
  autopilot_system: null       # the autopilot's system id; null: the first autopilot HEARTBEAT's, then pinned
  message: odometry            # odometry (ODOMETRY) | vision_position (VISION_POSITION/SPEED_ESTIMATE)
  rate_hz: 20.0                # steady output rate, 10..30 Hz (EKF3 drops samples < 20 ms apart)
  reset_jump_m: 2.0            # a correction larger than this increments reset_counter
  lost_action: stop            # estimator lost: stop sending | quality (quality -1 for max_propagation_s, then stop)
  max_propagation_s: 1.0       # output stops this long after the last estimate
  origin_wait_gps_s: 5.0       # with GPS, give the autopilot this long to set its own origin
  gps_recover_s: 3.0           # GPS must stay good this long before switching back to it
  ekf_source: switch           # switch: go to external nav when GPS is lost | always: stay on it
  ekf_source_set_external: 2   # EK3_SRCn set that uses ExternalNav
  ekf_source_set_gps: 1
  signing:
    key_file: null             # 32-byte MAVLink 2 signing secret (raw or hex); null = unsigned
    link_id: 0
    require_signed: false      # refuse unsigned incoming traffic
  initial_pose:
    source: autopilot          # autopilot: GPS position and heading at start | config: below
    lat_deg: null
    lon_deg: null
    heading_deg: null
    gps_settle_s: 8.0          # autopilot: GPS good this long first (its heading gains the declination)

daemon:
  status_interval_s: 5.0       # status line period
  estimator_timeout_s: 2.0     # no estimate this long: the estimator is unhealthy
  max_restarts: 5              # a task that crashes more often than this is given up
  recordings_dir: /var/lib/coastal-companion/recordings

logging:
  level: INFO
