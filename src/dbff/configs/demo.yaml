# `dbff demo`: the whole pipeline on the built-in world in minutes on 2 CPU cores. It keeps the
# paper's 2 cm cells and 30 m forward range (so its pictures show the real claim: dense near,
# sparse far) on a narrower 8 m lateral band, one 60 m training drive and one held-out drive of
# another seed, and trains each model briefly. Quality claims live in benchmarks/quality.py.
# Budget (15 min on 2 cores, quiet): with 80 steps (40 adversarial) and 5 evaluated samples the
# demo took 1016 s, with 64 (16) and 3 samples 910 s. An adversarial step costs about 3x an L1-only
# one (4 s vs 1.25 s here) and each FID costs a fixed ~4 s (a 2048 x 2048 matrix square root; 20
# of them with the truth target), so the demo keeps 15 of its 60 steps adversarial, scores 3
# held-out samples against the label only (`dbff evaluate` scores simulated stores against the
# truth too by default), and clusters one sample.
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
  costmap_eval_samples: 2
model:
  base_channels: 16
loss:
  warmup_steps: 45
train:
  max_steps: 60
  batch_size: 2
  crop: [strip, 128]
  precision: auto   # bf16 autocast where the CPU or GPU computes bf16 natively, else fp32
  val_every_steps: 0
  val_max_batches: 2
  num_workers: 0
  ckpt_every_steps: 1000
  log_every_steps: 10
evaluate:
  max_samples: 3
  fid_max_tiles_per_map: 4
  truth: false
cluster:
  max_samples: 1
