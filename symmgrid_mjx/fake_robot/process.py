"""`FakeRobotProcess`: a fake robot server in a child process on a free loopback port (tests, benchmarks).

Runs `python -m symmgrid_mjx.fake_robot --port 0 ARGS...` (JAX on the CPU unless `env` says otherwise),
waits for its ready line and exposes its URL. A daemon thread drains the child's stdout; stderr goes
to `stderr_path` (a temporary file if not given). Stdlib only: nothing of the simulator loads here.
"""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path

READY_RE = re.compile(r"ready on (http://\S+/)")


class FakeRobotProcess:
    """A running `fake-robot` child: `.url`, `.port`, `.alive()`, `.stop()` (SIGTERM), `.kill()` (SIGKILL).

    RuntimeError (with the tail of the child's stderr) if it is not ready within `timeout` s.
    Usable as a context manager (stops on exit).
    """

    def __init__(self, *args: str, env: Mapping[str, str] | None = None, stderr_path: Path | None = None,
                 timeout: float = 300.0) -> None:  # a loaded 2-core CI host has taken > 120 s
        child_env = dict(os.environ, JAX_PLATFORMS="cpu") | dict(env or {})
        self._own_stderr = stderr_path is None
        if stderr_path is None:
            fd, name = tempfile.mkstemp(prefix="fake_robot_", suffix=".err")
            os.close(fd)
            stderr_path = Path(name)
        self.stderr_path = Path(stderr_path)
        self._err = open(self.stderr_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "symmgrid_mjx.fake_robot", "--port", "0", *args],
            stdout=subprocess.PIPE, stderr=self._err, text=True, env=child_env,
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
        err = self.stderr_text()[-2000:]
        self.stop()
        raise RuntimeError(f"fake robot did not become ready: {err}")

    @property
    def port(self) -> int:
        return int(self.url.rstrip("/").rsplit(":", 1)[1])

    def stderr_text(self) -> str:
        """What the child wrote to stderr so far (all of it, after `stop()`)."""
        if self._err.closed:
            return self._final_stderr
        self._err.flush()
        return self.stderr_path.read_text()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL (a crash, as far as clients can tell)."""
        if self.alive():
            self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> int:
        """SIGTERM (a clean shutdown), SIGKILL after 30 s; returns the exit code."""
        if self.alive():
            self.proc.terminate()
            try:  # generous: on a loaded 2-core machine the threads' shutdown has taken over 10 s
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if not self._err.closed:
            self._err.close()
            self._final_stderr = self.stderr_path.read_text()
            if self._own_stderr:
                self.stderr_path.unlink(missing_ok=True)
        return self.proc.returncode

    def __enter__(self) -> FakeRobotProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
