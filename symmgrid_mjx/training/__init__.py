"""Training: the jitted loop, checkpoints and metrics."""
