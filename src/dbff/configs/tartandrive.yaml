# TartanDrive 2.0 processed runs (kitti/all_topics/<run>/) at the paper's setting: 30 m x 30 m at
# 2 cm, samples on the stereo stamps. Section `tartandrive` = dbff.sources.tartandrive.TartanDriveConfig
# (these values are its defaults, written out to edit): extrinsics are T_vehicle_sensor unless
# `inverse: true` (then T_sensor_vehicle). The camera's are TartanDrive 2.0's published vehicle-to-camera numbers
# (optical frame); the LiDAR and IMU identities are assumptions, not published calibration.
grid:
  length_m: 30.0
  width_m: 30.0
  res_m: 0.02
  proximal_m: 6.0
mapper:
  rgb_strategy: closest
  rgb_source: stereo
  height_strategy: idw
  height_source: lidar
fusion:
  clock: stereo
tartandrive:
  odometry: super_odom
  max_gap_s: 0.5
  stereo:
    xyz_m: [0.17265, -0.15227, 0.05708]
    quat_xyzw: [0.55940, -0.54718, 0.44603, 0.43442]
    inverse: true
  velodyne_0: {xyz_m: [0.0, 0.0, 0.0], quat_xyzw: [0.0, 0.0, 0.0, 1.0], inverse: false}
  velodyne_1: {xyz_m: [0.0, 0.0, 0.0], quat_xyzw: [0.0, 0.0, 0.0, 1.0], inverse: false}
  livox: {xyz_m: [0.0, 0.0, 0.0], quat_xyzw: [0.0, 0.0, 0.0, 1.0], inverse: false}
  imu: {xyz_m: [0.0, 0.0, 0.0], quat_xyzw: [0.0, 0.0, 0.0, 1.0], inverse: false}
  shock_scale_m: 1.0
  wheel_radius_m: null
