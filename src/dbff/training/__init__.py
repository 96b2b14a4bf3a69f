"""Training: the losses, the sample stream, the Lightning module and the loop that writes checkpoints.

Only this package imports Lightning; importing :mod:`dbff.training.loop` itself imports nothing."""
