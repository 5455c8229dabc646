"""MJCF assets (FR3 and task scenes), importable so that wheels carry them: see envs.fr3.asset_dir."""
