# The paper's setting (Aich et al.): 30 m forward x 30 m lateral at 2 cm; RGB Closest from stereo,
# height IDW-Avg from LiDAR. Sections: grid, sim, mapper, fusion, store.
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
