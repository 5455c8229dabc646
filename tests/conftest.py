"""Process-wide test settings, set before imports: headless MuJoCo rendering (osmesa), quiet Warp, and a
cheaper XLA:CPU compile."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
# XLA:CPU without LLVM's backend optimizations: the suite is mostly compiles of small programs, and this
# cut test_agent_rlpd.py from 217 to 153 s on 2 cores (runtime of these tiny shapes barely changes).
os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS", ""),
                                                 "--xla_backend_optimization_level=0"]))
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

try:
    import warp as wp

    wp.config.quiet = True
except ImportError:  # pragma: no cover - warp is a hard dependency
    pass
