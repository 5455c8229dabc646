"""Helpers shared by the benchmark scripts: the device name and header recorded in every JSON, atomic writes."""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
from pathlib import Path

import jax


def device_name() -> str:
    d = jax.devices()[0]
    return d.device_kind if d.platform != "cpu" else f"cpu ({os.cpu_count()} cores, {platform.processor() or 'x86'})"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def header(benchmark: str) -> dict[str, str]:
    """The fields every benchmark JSON starts with: benchmark, device, date, jax version, the command line,
    and XLA_FLAGS (None when unset), since flags such as XLA's command-buffer set change the timings."""
    return {"benchmark": benchmark, "device": device_name(), "date": datetime.date.today().isoformat(),
            "jax": jax.__version__, "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "xla_flags": os.environ.get("XLA_FLAGS")}


def atomic_write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(payload, indent=2) + "\n").encode())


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
