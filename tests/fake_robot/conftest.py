"""Fixtures for tests/fake_robot: a `python -m symmgrid_mjx.fake_robot` child process (headless, JAX on the
CPU) with fault injection and a token, one per test module, checked for a clean SIGTERM shutdown."""

from __future__ import annotations

import os

import pytest

from symmgrid_mjx.fake_robot import FakeRobotProcess

TOKEN = "test-token-123"
HEADLESS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "JAX_PLATFORMS": "cpu",
            "SYMMGRID_ROBOT_TOKEN": "",  # a token in the caller's environment must not leak in
            # the suite's compilation cache for child processes (tests/conftest.py): servers share compiles
            "JAX_COMPILATION_CACHE_DIR": os.environ.get("SYMMGRID_TEST_JAX_CACHE", "")}


@pytest.fixture(scope="module")
def server():
    srv = FakeRobotProcess("--debug", "--token", TOKEN, env=HEADLESS)
    yield srv
    code = srv.stop()
    err = srv.stderr_text()
    assert "Traceback" not in err
    assert code == 0, err[-500:]  # clean shutdown on SIGTERM
