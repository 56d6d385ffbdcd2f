"""Training: the trainer, losses, checkpoints and the run settings."""
