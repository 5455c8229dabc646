"""Process-wide test settings: headless MuJoCo rendering (osmesa) and quiet Warp, set before imports."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

try:
    import warp as wp

    wp.config.quiet = True
except ImportError:  # pragma: no cover - warp is a hard dependency
    pass
