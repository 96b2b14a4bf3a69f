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
# Training (the paper does not publish its schedule or loss weights; ours): Bayes-UNet/e2 at base
# width 16 on 256-row strips (the full 30 m forward extent), L1 warm-up, then the GAN terms.
model:
  name: bayes-unet-e2
  base_channels: 16
loss:
  l_rec: 1.0
  l_adv: 0.01
  l_perp: 0.1
  warmup_steps: 2000
  perceptual: auto
train:
  batch_size: 8
  crop: [strip, 256]
  max_steps: 50000
  lr_g: 2.0e-4
  lr_d: 2.0e-4
  val_every_steps: 1000
  ckpt_every_steps: 2000
  precision: auto   # bf16 autocast where the CPU or GPU computes bf16 natively, else fp32
