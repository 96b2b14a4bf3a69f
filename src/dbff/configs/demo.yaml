# `dbff demo`: the whole pipeline on the built-in world in minutes on 2 CPU cores. It keeps the
# paper's 2 cm cells and 30 m forward range (so its pictures show the real claim: dense near,
# sparse far) on a narrower 8 m lateral band, one 60 m training drive and one held-out drive of
# another seed, and trains each model briefly. Quality claims live in benchmarks/quality.py.
#
# Budget: under 8 minutes on 2 cores in fp32 (no bf16 needed). On a 2-core Skylake Xeon (AVX-512
# without bf16, so fp32) the previous settings (60 steps of two 128-row strips, the last 15
# adversarial, 4 FID tiles per map, full-band clustering) took 1070 s: simulate 141 s, training
# 189 / 248 / 276 s, evaluate 63 s. The simulation costs about 300 CPU-seconds for the two drives
# whatever the split; an adversarial step costs 3-4x an L1 step (the discriminator sees the full
# 30 m strip). So the demo trains on one 96-row strip per step with a 4-wide discriminator for 30
# steps, the last 6 adversarial, scores Table I on 3 held-out samples against the label only with
# one FID tile per map (`dbff evaluate` scores simulated stores against the truth too by default),
# and computes costmap features and clusters on the central 200 rows (4 m) of the band. A schedule
# this short needs a larger generator learning rate than the default 2e-4: with it the 30-step
# models trailed the input itself on height (MAE 0.108-0.151 m against 0.113 m); at 1e-3 UNet and
# Bayes-UNet/e2 reached 0.047 / 0.045 m and beat the NN fill on RGB MAE (0.077 vs 0.081); at 3e-3
# Bayes-UNet/e2 got worse again (0.055 m).
grid:
  length_m: 30.0
  width_m: 8.0
  res_m: 0.02
  proximal_m: 6.0
sim:
  length_m: 60.0
fusion:
  sample_every_frames: 2
demo:
  train_seed: 0
  test_seed: 1
  train_length_m: 60.0
  test_length_m: 45.0
  models: [unet, unet-e2, bayes-unet-e2]
  show_samples: 4
  costmap_eval_samples: 2
model:
  base_channels: 16
loss:
  warmup_steps: 24
  d_base_channels: 4
  # Discriminator feature matching, not VGG16: the published VGG16 is a 528 MB download on first
  # use and several times slower per step on a CPU than the 6 adversarial steps it would serve.
  perceptual: feature-matching
train:
  val_fraction: 0   # scored on the held-out drive instead (a gapped validation split would drop half of a 60 m drive)
  lr_g: 1.0e-3
  max_steps: 30
  batch_size: 1
  crop: [strip, 96]
  precision: auto   # bf16 autocast where the CPU or GPU computes bf16 natively, else fp32
  val_every_steps: 0
  val_max_batches: 2
  num_workers: 0
  ckpt_every_steps: 1000
  log_every_steps: 10
evaluate:
  max_samples: 3
  fid_max_tiles_per_map: 1
  truth: false
costmap:
  rows: 200
cluster:
  max_samples: 1
  rows: 200
  random_seeds: 1
  kmeans_seeds: 2
