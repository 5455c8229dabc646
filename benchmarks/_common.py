"""Helpers shared by the benchmark scripts: the device name recorded in every JSON, atomic writes."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import jax


def device_name() -> str:
    d = jax.devices()[0]
    return d.device_kind if d.platform != "cpu" else f"cpu ({os.cpu_count()} cores, {platform.processor() or 'x86'})"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
