# The built-in off-road world at its defaults: 150 m of trail, TartanDrive-2.0-like sensors
# (stereo 512 x 272 rendered from the 1024 x 544 intrinsics, two VLP-32C, a Livox Mid-70).
sim:
  seed: 0
  name: sim
  length_m: 150.0
  poses_hz: 10.0
