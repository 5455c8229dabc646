"""Contact sheets (PNG) and clips (GIF) of camera observations; host NumPy, written atomically."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from symmgrid_mjx.fileio import atomic_write


def _upscale(img: np.ndarray, min_side: int) -> np.ndarray:
    k = max(1, int(np.ceil(min_side / img.shape[0])))
    return np.kron(img, np.ones((k, k, 1), img.dtype)) if k > 1 else img


def tile(frames: Sequence[dict[str, np.ndarray]], cameras: Sequence[str], min_side: int = 128) -> np.ndarray:
    """Rows = frames (e.g. worlds or time), columns = cameras, 2 px grey gutters."""
    rows = []
    for f in frames:
        cells = [_upscale(np.asarray(f[c], np.uint8), min_side) for c in cameras]
        h = cells[0].shape[0]
        gut = np.full((h, 2, 3), 40, np.uint8)
        rows.append(np.concatenate(sum(([c, gut] for c in cells), [])[:-1], 1))
    w = rows[0].shape[1]
    hgut = np.full((2, w, 3), 40, np.uint8)
    return np.concatenate(sum(([r, hgut] for r in rows), [])[:-1], 0)


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    import imageio.v2 as imageio

    return atomic_write(Path(path), lambda tmp: imageio.imwrite(tmp, image, format="png"))


def write_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 10.0) -> Path:
    import imageio.v2 as imageio

    return atomic_write(
        Path(path), lambda tmp: imageio.mimsave(tmp, list(frames), format="gif", duration=1.0 / fps, loop=0)
    )
