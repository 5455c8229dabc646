"""Helpers shared by the benchmark scripts: the run fields every results JSON carries, atomic writes.

Every JSON in benchmarks/results/ starts with `benchmark`, `command`, `device`, `date` and `git_commit`
(what `python benchmarks/report.py` prints for each run); `write_result` adds them and writes atomically:

    from _common import write_result
    write_result(RESULTS / f"my_bench_{tag}.json", "my_bench", {"rows": rows})
"""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def device_name() -> str:
    """The JAX device kind, e.g. "NVIDIA H100 80GB HBM3", or "cpu (2 cores)"."""
    import jax

    d = jax.devices()[0]
    return d.device_kind if d.platform != "cpu" else f"cpu ({os.cpu_count()} cores)"


def command() -> str:
    """This process's command line as a user at the repo root types it: `python benchmarks/x.py --flag v`."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(ROOT)
    except ValueError:
        pass
    return " ".join(["python", script.as_posix(), *sys.argv[1:]])


def git_commit() -> str | None:
    """The short hash of the checkout's HEAD, or None outside git."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def utc_date() -> str:
    return datetime.datetime.now(datetime.UTC).date().isoformat()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def header(benchmark: str) -> dict[str, Any]:
    """The fields every benchmark JSON starts with: benchmark, command, device, date (UTC), git_commit, the jax
    version and XLA_FLAGS (None when unset), since flags such as XLA's command-buffer set change the timings."""
    import jax

    return {"benchmark": benchmark, "command": command(), "device": device_name(), "date": utc_date(),
            "git_commit": git_commit(), "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS")}


def atomic_write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(payload, indent=2) + "\n").encode())


def write_result(path: Path, benchmark: str, payload: dict[str, Any]) -> dict[str, Any]:
    """Write `payload` to `path` atomically, after `header(benchmark)` (payload keys win); returns the document."""
    doc = {**header(benchmark), **payload}
    atomic_write_json(Path(path), doc)
    return doc


_WARP_CAPTURES = [0]


def warp_captures() -> int | None:
    """How many CUDA-graph captures Warp has begun in this process (None without warp).

    Counts entries into `warp.ScopedCapture`, which Warp's JAX FFI uses for every graph it captures
    (a first call, or, in the default graph mode, a call with buffer addresses it has not seen). The
    first call patches the class once; a benchmark reads the count before and after a timed loop.
    """
    try:
        import warp as wp
    except ImportError:
        return None
    cls = wp.ScopedCapture
    if not getattr(cls, "_symmgrid_counted", False):
        enter = cls.__enter__

        def counted_enter(self, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
            _WARP_CAPTURES[0] += 1
            return enter(self, *a, **k)

        cls.__enter__ = counted_enter
        cls._symmgrid_counted = True
    return _WARP_CAPTURES[0]
