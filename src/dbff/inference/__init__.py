"""Running trained models: checkpoints read without the trainer, the Completer, predictions over stores."""
