# A quick look at the built-in world (the README's main job): 60 m of trail with the full sensor
# models at the paper's grid (30 m x 30 m at 2 cm), a sample every 0.2 s: about 15 pairs.
sim:
  seed: 0
  name: small
  length_m: 60.0
fusion:
  sample_every_frames: 2
# Training for a quick look (`dbff train --preset small`): a short schedule on 256-row strips.
model:
  name: bayes-unet-e2
  base_channels: 16
loss:
  warmup_steps: 50
train:
  batch_size: 2
  crop: [strip, 256]
  max_steps: 200
  val_every_steps: 100
  ckpt_every_steps: 100
