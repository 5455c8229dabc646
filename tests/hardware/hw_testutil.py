"""Shared helpers for tests/hardware: a fake-robot server process on a free loopback port, a free port,
a recording, faster `sleep` for the env's fixed waits, and a tiny random-weight policy checkpoint saved in
the learner's format (symmgrid_mjx.checkpoint)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import jax
import numpy as np

from symmgrid_mjx.fake_robot import FakeRobotProcess

TOKEN = "test-token-123"
HEADLESS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "JAX_PLATFORMS": "cpu",
            "SYMMGRID_ROBOT_TOKEN": "",  # a token in the caller's environment must not leak in
            # the suite's compilation cache for child processes (tests/conftest.py): servers share compiles
            "JAX_COMPILATION_CACHE_DIR": os.environ.get("SYMMGRID_TEST_JAX_CACHE", "")}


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
    directions: bool = False,
) -> Path:
    """A random-weight conv policy checkpoint (the learner's format) with its spec; returns run_dir.
    `directions`: a reset-free checkpoint, the policy (forward) and a "backward" one (other weights)."""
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
    def policy(k: int) -> nets.PolicyParams:
        p = nets.init_params(cfg, jax.random.PRNGKey(k), obs, num_critics=2)
        return nets.PolicyParams(encoder=p["encoder"], actor=p["actor"], config=cfg)

    spec = pol.spec_from_observation(obs, action_dim, task, batched=True)
    others = {"backward": policy(seed + 1)} if directions else None
    ckpt.save_checkpoint(run_dir, 1, {"step": np.int32(1)}, policy=policy(seed), policies=others, spec=spec)
    return run_dir


def save_constant_classifier(folder: Path, task: str, image_size: int, cameras: tuple[str, ...],
                             success: bool) -> Path:
    """A reward classifier folder (`reward.save_classifier`) whose answer is always `success`: the logit
    layer's kernel zeroed, its bias +-20."""
    from symmgrid_mjx import reward as rw
    from symmgrid_mjx.agents import NetworkConfig
    from symmgrid_mjx.agents import classifier as C

    net = NetworkConfig(image_keys=cameras, use_proprio=False, conv_features=(4, 4), hidden_dims=(8,),
                        bottleneck_dim=4, num_spatial_blocks=2)
    cfg = C.ClassifierConfig(network=net)
    frames = {c: np.zeros((1, image_size, image_size, 3), np.uint8) for c in cameras}
    params = jax.tree.map(np.asarray, C.init_classifier(cfg, frames, jax.random.PRNGKey(0)))
    logit = params["params"]["logit"]
    logit["kernel"] = np.zeros_like(logit["kernel"])
    logit["bias"] = np.full_like(logit["bias"], 20.0 if success else -20.0)
    return rw.save_classifier(folder, rw.ClassifierSpec(task, image_size, cfg), params)
