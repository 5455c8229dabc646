"""Shared helpers for tests/hardware: a fake-robot server process on a free loopback port, and a tiny
random-weight policy checkpoint saved in the learner's format (training.checkpoint)."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np

READY_RE = re.compile(r"ready on (http://[\d.]+:\d+/)")
TOKEN = "test-token-123"


class ServerProc:
    """`python -m symmgrid_mjx.hardware.fake_robot --port 0 ...`; waits for its ready line."""

    def __init__(self, *args: str, log_dir: Path, timeout: float = 90.0) -> None:
        env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", JAX_PLATFORMS="cpu")
        self.stderr_path = log_dir / f"fake_robot_{time.monotonic_ns()}.err"
        self._err = open(self.stderr_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "symmgrid_mjx.hardware.fake_robot", "--port", "0", *args],
            stdout=subprocess.PIPE, stderr=self._err, text=True, env=env,
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in self.proc.stdout], daemon=True).start()
        deadline = time.monotonic() + timeout
        self.url = ""
        while time.monotonic() < deadline and self.proc.poll() is None:
            try:
                m = READY_RE.search(lines.get(timeout=0.2))
            except queue.Empty:
                continue
            if m:
                self.url = m.group(1)
                return
        err = self.stderr_path.read_text()[-2000:]
        self.stop()
        raise RuntimeError(f"fake robot did not become ready: {err}")

    @property
    def port(self) -> int:
        return int(self.url.rstrip("/").rsplit(":", 1)[1])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL (a crash, as far as clients can tell)."""
        if self.alive():
            self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._err.close()


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def save_tiny_policy(
    run_dir: Path,
    task: str = "peg_insert",
    cameras: tuple[str, ...] = ("wrist_1", "wrist_2"),
    image_size: int = 128,
    action_dim: int = 6,
    seed: int = 0,
) -> Path:
    """A random-weight conv policy checkpoint (the learner's format) with its spec; returns run_dir."""
    from symmgrid_mjx import policy as pol
    from symmgrid_mjx.agents import networks as nets
    from symmgrid_mjx.training import checkpoint as ckpt

    cfg = nets.NetworkConfig(
        image_keys=cameras, action_dim=action_dim, conv_features=(8, 8), conv_strides=(4, 4),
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
