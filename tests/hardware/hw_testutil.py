"""Shared helpers for tests/hardware: a fake-robot server process on a free loopback port, a free port,
a recording, faster `sleep` for the env's fixed waits, and a tiny random-weight policy checkpoint saved in
the learner's format (symmgrid_mjx.checkpoint)."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import jax
import numpy as np

from symmgrid_mjx.fake_robot import FakeRobotProcess

TOKEN = "test-token-123"
HEADLESS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "JAX_PLATFORMS": "cpu",
            "SYMMGRID_ROBOT_TOKEN": ""}  # a token in the caller's environment must not leak in


def start_server(*args: str, env: dict[str, str] | None = None) -> FakeRobotProcess:
    """`python -m symmgrid_mjx.fake_robot --port 0 ARGS` (headless, JAX on the CPU, `env` added), once it is
    ready; `.stderr_text()` has what it wrote to stderr."""
    return FakeRobotProcess(*args, env=HEADLESS | (env or {}))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FastSleep:
    """An env `sleep` that records each requested wait (`calls`) and sleeps `scale` of it, so SERL's reset
    (4.1 s of fixed waits) runs in a fraction of the time with the very same requests."""

    def __init__(self, scale: float = 0.1) -> None:
        self.scale = scale
        self.calls: list[float] = []

    def __call__(self, seconds: float) -> None:
        self.calls.append(seconds)
        time.sleep(seconds * self.scale)


def save_tiny_policy(
    run_dir: Path,
    task: str = "peg_insert",
    cameras: tuple[str, ...] = ("wrist_1", "wrist_2"),
    image_size: int = 128,
    action_dim: int = 6,
    seed: int = 0,
) -> Path:
    """A random-weight conv policy checkpoint (the learner's format) with its spec; returns run_dir."""
    from symmgrid_mjx import checkpoint as ckpt
    from symmgrid_mjx import policy as pol
    from symmgrid_mjx.agents import networks as nets

    cfg = nets.NetworkConfig(
        image_keys=cameras, action_dim=action_dim, conv_features=(8, 8),
        hidden_dims=(32, 32), bottleneck_dim=16, proprio_latent_dim=8,
    )
    r = np.random.default_rng(seed)
    obs = {"state": r.normal(size=(1, 19)).astype(np.float32)}
    obs |= {c: r.integers(0, 256, (1, image_size, image_size, 3), dtype=np.uint8) for c in cameras}
    p = nets.init_params(cfg, jax.random.PRNGKey(seed), obs, num_critics=2)
    params = nets.PolicyParams(encoder=p["encoder"], actor=p["actor"], config=cfg)
    spec = pol.spec_from_observation(obs, action_dim, task, batched=True)
    ckpt.save_checkpoint(run_dir, 1, {"step": np.int32(1)}, policy=params, spec=spec)
    return run_dir
