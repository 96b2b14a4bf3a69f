# A quick run for tests and the demo: 40 m of trail, full sensor models.
sim:
  seed: 0
  name: small
  length_m: 40.0
