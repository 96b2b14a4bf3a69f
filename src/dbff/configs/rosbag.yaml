# TartanDrive 2.0 raw logs (ROS1 bags; ROS2 bags and .mcap alike) at the paper's setting: 30 m x 30 m
# at 2 cm, samples on the stereo stamps. Section `rosbag` = dbff.sources.rosbag.RosbagConfig (these
# values are its defaults, written out to edit; an empty topic switches it off). Clouds are placed
# by their header.frame_id through /tf_static; `extrinsics` gives frames it does not link, e.g.
#   extrinsics:
#     - {frame: livox_frame, xyz_m: [0.3, 0.0, 1.2], quat_xyzw: [0, 0, 0, 1], inverse: false}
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
rosbag:
  stereo: /deep_cloud
  velodyne_0: /velodyne_1/velodyne_points
  velodyne_1: /velodyne_2/velodyne_points
  livox: /livox/lidar
  odometry: /integrated_to_init
  imu: /multisense/imu/imu_data
  shock: /shock_pos
  wheel_rpm: /wheel_rpm
  tf_static: /tf_static
  extrinsics: []
  point_time: true
  max_gap_s: 0.5
  shock_scale_m: 1.0
  wheel_radius_m: null
