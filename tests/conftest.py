"""Process-wide test settings, set before imports: headless MuJoCo rendering (osmesa), quiet Warp, and a
cheaper XLA:CPU compile; and the xdist groups (which tests share a worker) and the order they start in."""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
# XLA:CPU without LLVM's backend optimizations: the suite is mostly compiles of small programs, and this
# cut test_agent_rlpd.py from 217 to 153 s on 2 cores (runtime of these tiny shapes barely changes).
os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS", ""),
                                                 "--xla_backend_optimization_level=0"]))
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
# A JAX compilation cache for the suite's child processes (fake-robot servers and `deploy`, to which
# tests/hardware and tests/fake_robot pass it as JAX_COMPILATION_CACHE_DIR): a dozen of them compile the same
# controller, render and policy programs; a server started after the first one of its kind took ~14 instead of
# ~21 s of CPU. Made by the first process (the xdist controller: its workers inherit it), removed when it exits.
# The test processes themselves do not use it.
if not os.environ.get("SYMMGRID_TEST_JAX_CACHE"):
    os.environ["SYMMGRID_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="symmgrid_test_jax_cache_")
    atexit.register(shutil.rmtree, os.environ["SYMMGRID_TEST_JAX_CACHE"], True)

try:
    import warp as wp

    wp.config.quiet = True
except ImportError:  # pragma: no cover - warp is a hard dependency
    pass

# Long files that share no session fixture with the rest of their folder: each is a group of its own, so
# the two workers can balance (a folder's group runs on one worker from start to end).
OWN_GROUP = ("training/test_classifier.py", "training/test_fixed_camera.py", "training/test_reset_free.py",
             "envs/test_env_brax.py", "envs/test_env_exit.py")
# Rough seconds of the groups on 2 cores with a cold compile cache (a full `-n 2` run; both workers busy, so each
# test's time includes the other worker's share); the others count SECONDS_PER_TEST per test. Longest first: a
# long group handed out last would leave the other worker idle.
GROUP_SECONDS = {"envs": 340, "training": 260, "hardware": 240, "study": 230, "fake_robot": 155, "agents": 120,
                 "symmetry": 100, "buffer": 100, "training/test_reset_free.py": 90, "training/test_classifier.py": 80,
                 "training/test_fixed_camera.py": 75, "envs/test_env_brax.py": 60, "robot": 58,
                 "envs/test_env_exit.py": 42}
SECONDS_PER_TEST = 1.5


def group_of(path: Path) -> str:
    """The xdist group of a test file: its folder under tests/ ("top" for tests/test_*.py), or the file
    itself where OWN_GROUP names it."""
    parts = path.relative_to(Path(__file__).parent).parts
    rel = "/".join(parts)
    return rel if rel in OWN_GROUP else parts[0] if len(parts) > 1 else "top"


def pytest_configure(config) -> None:
    # xdist hands out groups in order of their test count by default; keep the collection order instead,
    # which pytest_collection_modifyitems sorts longest group first (read by the controller's scheduler).
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items) -> None:
    """Under pytest-xdist (`-n 2 --dist loadgroup`, the README's test command), each group (a test folder,
    or a file of OWN_GROUP) runs on one worker, so a folder's session fixtures (compiled envs, the shared
    trainers) are built once; groups start longest first."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    import pytest

    groups = {}
    for item in items:
        groups[item] = group_of(Path(item.path))
        item.add_marker(pytest.mark.xdist_group(groups[item]))
    if hasattr(config, "workerinput"):  # a worker: the order it reports is the order the controller hands out
        counts = {}
        for g in groups.values():
            counts[g] = counts.get(g, 0) + 1
        cost = {g: GROUP_SECONDS.get(g, SECONDS_PER_TEST * n) for g, n in counts.items()}
        items.sort(key=lambda item: -cost[groups[item]])  # stable: a group's tests keep their order
