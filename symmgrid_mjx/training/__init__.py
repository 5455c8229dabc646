"""Training: the nested run config, the jitted programs, the host runner, and what a run writes (logs)."""
