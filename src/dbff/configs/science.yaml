# `benchmarks/quality.py --scale science`: the model comparison at a scale two CPU cores can train
# to a plateau, several times over. The paper's 30 m x 30 m ego map and its 6 m proximal split, the
# built-in world and its sensors unchanged, mapped into 8 cm cells (375 x 375) instead of 2 cm
# (1500 x 1500): 16x fewer cells per map, so a training step on a 64-row strip (5 m x 30 m) costs
# about a twentieth of a 2 cm step. Measured on 2 cores (fp32): the 8 worlds' data in 9 min, one
# 600-step run in 5-9 min (UNet 5-7, UNet/e2 6.5-9, Bayes-UNet/e2 8-9) on an AMD EPYC (Zen 3);
# about 3x longer on a 2.0 GHz Xeon (Skylake). What changes with the cell size: a cell gathers 16x
# more points, so the input is denser at every range (the far-range problem is milder than at
# 2 cm); the models' receptive fields span 4x more ground. The 2 cm comparison runs too (`--scale paper`), shorter.
grid:
  length_m: 30.0
  width_m: 30.0
  res_m: 0.08
  proximal_m: 6.0
fusion:
  sample_every_frames: 2
model:
  base_channels: 16
loss:
  warmup_steps: 450
  d_base_channels: 8
train:
  lr_g: 1.0e-3
  max_steps: 600
  batch_size: 4
  crop: [strip, 64]
  precision: auto   # bf16 autocast where the CPU or GPU computes bf16 natively, else fp32
  val_every_steps: 100
  val_max_batches: 8
  num_workers: 0
  ckpt_every_steps: 100
  log_every_steps: 50
evaluate:
  fid_tile: 64
  fid_max_tiles_per_map: 8
