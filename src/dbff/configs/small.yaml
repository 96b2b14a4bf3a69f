# A quick look at the built-in world (the README's main job): 60 m of trail with the full sensor
# models at the paper's grid (30 m x 30 m at 2 cm), a sample every 0.2 s: about 15 pairs.
sim:
  seed: 0
  name: small
  length_m: 60.0
fusion:
  sample_every_frames: 2
