"""MJCF assets (FR3 and task scenes), importable so that wheels carry them: see envs.assets.asset_dir."""
