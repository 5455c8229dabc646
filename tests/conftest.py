"""Process-wide test settings, set before imports: headless MuJoCo rendering (osmesa), quiet Warp, and a
cheaper XLA:CPU compile."""

import os
from pathlib import Path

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


def pytest_collection_modifyitems(config, items) -> None:
    """Under pytest-xdist (`-n 2 --dist loadgroup`, the README's test command), each test folder runs on
    one worker, so a folder's session fixtures (compiled envs, the shared trainers) are built once."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    import pytest

    root = Path(__file__).parent
    for item in items:
        parts = Path(item.path).relative_to(root).parts
        item.add_marker(pytest.mark.xdist_group(parts[0] if len(parts) > 1 else "top"))
