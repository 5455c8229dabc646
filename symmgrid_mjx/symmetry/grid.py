"""The K x K grid of planar translations (SymmGrid's symmetry workspace) and its validated config.

Owns: `SymmetryConfig` (K, width, the frame the translations are applied in, the out-of-box policy),
`GridParams` (K and width as arrays: per-run data under jit/vmap) and the grid formula, twice: the
NumPy reference `grid_offsets`/`grid_translations` (host, float64) and `copy_translation`, the same
formula in jax.numpy on traced (K, width), which is what the learner's jitted sampling uses.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Frame = Literal["relative", "base"]
OutOfBox = Literal["keep", "mask", "resample"]
HomographyMode = Literal["exact", "calibrated"]
_FRAMES = ("relative", "base")
_OUT_OF_BOX = ("keep", "mask", "resample")
HOMOGRAPHY_MODES = ("exact", "calibrated")


def grid_offsets(K: int, width: float) -> np.ndarray:
    """The K offsets from the end-effector on one axis: -W/2 + (2b - 1) W / (2K), b = 1..K (float64)."""
    _check_k(K)
    _check_width(width, math.inf)
    b = np.arange(1, K + 1, dtype=np.float64)
    # Same value as -W/2 + (2b - 1) W / (2K), written so the centre offset (odd K) is exactly 0.
    return (2.0 * b - 1.0 - K) * width / (2.0 * K)


def grid_translations(K: int, width: float) -> np.ndarray:
    """(K^2, 2) translations t_k; copy k = i * K + j has offset (x_i, y_j), x-major (float64)."""
    o = grid_offsets(K, width)
    gx, gy = np.meshgrid(o, o, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1)


class GridParams(NamedTuple):
    """K and width of one run's grid as arrays, so runs with different grids share one compiled program.

    K: int32, width: float32 (metres); scalars for one run, or stacked along a leading axis for a
    batch of runs (vmap over it). Build from a config with `grid_params`.
    """

    K: jax.Array
    width: jax.Array


def grid_params(config: SymmetryConfig) -> GridParams:
    """The config's (K, width) as int32/float32 scalars."""
    return GridParams(jnp.asarray(config.K, jnp.int32), jnp.asarray(config.width, jnp.float32))


def copy_translation(grid: GridParams, k: jax.Array) -> jax.Array:
    """(..., 2) float32 translation t_k of copy k = i * K + j (x-major, as `grid_translations`).

    Jittable; K, width and k broadcast together. Offsets (2b - 1 - K) W / (2K), b = i + 1, are exactly
    0.0 for the centre of an odd grid (K = 1 included). k must lie in [0, K^2).
    """
    K = jnp.asarray(grid.K, jnp.int32)
    w = jnp.asarray(grid.width, jnp.float32)
    k = jnp.asarray(k, jnp.int32)
    den = (2 * K).astype(jnp.float32)

    def offset(i: jax.Array) -> jax.Array:
        return (2 * i + 1 - K).astype(jnp.float32) * w / den

    return jnp.stack([offset(k // K), offset(k % K)], -1)


def identity_copy_index(K: int) -> int | None:
    """Index of the untranslated copy (the original) for odd K; None for even K (no zero offset)."""
    _check_k(K)
    return (K * K) // 2 if K % 2 == 1 else None


def _check_k(K: object) -> None:
    if isinstance(K, bool) or not isinstance(K, int | np.integer) or K < 1:
        raise ValueError(f"K={K!r} is invalid; allowed: a positive integer (1 = no augmentation)")


def _check_homographies(v: object) -> tuple[tuple[str, tuple[float, ...]], ...]:
    """((name, 9 floats), ...) from any sequence of (name, 9 numbers or 3x3) pairs (e.g. JSON lists)."""
    out = []
    for entry in v if isinstance(v, tuple | list) else [None]:
        try:
            name, m = entry
            flat = tuple(float(x) for x in np.asarray(m, np.float64).ravel())
        except (TypeError, ValueError):
            flat, name = (), None
        if not isinstance(name, str) or len(flat) != 9 or not all(math.isfinite(x) for x in flat):
            raise ValueError(f"exo_homographies entry {entry!r} is invalid; allowed: (camera name, 9 finite numbers)")
        out.append((name, flat))
    return tuple(out)


def _check_width(width: object, limit: float) -> None:
    if isinstance(width, bool) or not isinstance(width, int | float | np.floating | np.integer):
        raise ValueError(f"width={width!r} is invalid; allowed: a number of metres in (0, {limit}]")
    if not (0.0 < float(width) <= limit) or not math.isfinite(float(width)):
        raise ValueError(f"width={width!r} m is invalid; allowed: 0 < width <= workspace limit {limit} m")


@dataclasses.dataclass(frozen=True)
class SymmetryConfig:
    """How transitions are copied. Hashable (usable as a static jit argument).

    K, width: the grid (K^2 copies, square workspace of `width` m centred on the end effector).
    workspace_limit: the largest allowed width in m (the task's usable table extent).
    frame: "relative" = the reference: add t_k to the reset-relative tcp x, y; the world-plane
      displacement for the image warp is then (R_reset @ [t_k, 0])[:2], per transition.
      "base" = translate by t_k in the robot base xy plane; the relative state gets R_reset^T [t_k, 0].
    out_of_box: what to do with copies whose translated TCP (obs or next_obs) leaves the box:
      "keep" (the reference; no check), "mask" (draw uniformly, return `copy_valid` = 0 for them), or
      "resample" (draw uniformly among the in-box copies of that transition; the untranslated original
      with copy_index -1 if none is in the box).
    box_low, box_high: (x, y) bounds of the TCP position in metres, required for "mask"/"resample".
    box_frame: "base" = bounds on the absolute base-frame TCP xy (like SERL's safety box,
      `TaskParams.box_low[:2]`); "relative" = bounds on the reset-relative tcp x, y state entries.
    homography: where each fixed (exocentric) camera's plane->pixel M comes from: "exact" (the simulated
      camera's intrinsics and pose) or "calibrated" (RANSAC on rendered markers, as a user calibrates a real
      camera); training fills in the result.
    exo_homographies: ((camera, M as 9 row-major floats), ...) at the learning resolution on base-frame xy, as
      the run warps with them (filled in by training; a run directory's config.json keeps them for deploy).
    """

    K: int = 27
    width: float = 0.30
    workspace_limit: float = 1.0
    frame: Frame = "relative"
    out_of_box: OutOfBox = "keep"
    box_low: tuple[float, float] | None = None
    box_high: tuple[float, float] | None = None
    box_frame: Frame = "base"
    homography: HomographyMode = "exact"
    exo_homographies: tuple[tuple[str, tuple[float, ...]], ...] = ()

    def __post_init__(self) -> None:
        _check_k(self.K)
        if self.homography not in HOMOGRAPHY_MODES:
            raise ValueError(f"homography={self.homography!r} is invalid; allowed: {', '.join(HOMOGRAPHY_MODES)}")
        object.__setattr__(self, "exo_homographies", _check_homographies(self.exo_homographies))
        if not (isinstance(self.workspace_limit, int | float) and self.workspace_limit > 0):
            raise ValueError(f"workspace_limit={self.workspace_limit!r} is invalid; allowed: a number > 0")
        _check_width(self.width, float(self.workspace_limit))
        if self.frame not in _FRAMES:
            raise ValueError(f"frame={self.frame!r} is invalid; allowed: {', '.join(_FRAMES)}")
        if self.box_frame not in _FRAMES:
            raise ValueError(f"box_frame={self.box_frame!r} is invalid; allowed: {', '.join(_FRAMES)}")
        if self.out_of_box not in _OUT_OF_BOX:
            raise ValueError(f"out_of_box={self.out_of_box!r} is invalid; allowed: {', '.join(_OUT_OF_BOX)}")
        for name in ("box_low", "box_high"):
            v = getattr(self, name)
            if v is None:
                continue
            if len(v) != 2 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"{name}={v!r} is invalid; allowed: two finite numbers (x, y) in metres")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))
        if self.out_of_box != "keep" and (self.box_low is None or self.box_high is None):
            raise ValueError(f"out_of_box={self.out_of_box!r} needs box_low and box_high; allowed: both set")
        if self.box_low is not None and self.box_high is not None:
            if not all(lo < hi for lo, hi in zip(self.box_low, self.box_high, strict=True)):
                raise ValueError(f"box_low={self.box_low} must be < box_high={self.box_high} on each axis")
        object.__setattr__(self, "width", float(self.width))
        object.__setattr__(self, "K", int(self.K))

    @property
    def num_copies(self) -> int:
        return self.K * self.K

    @property
    def pitch(self) -> float:
        return self.width / self.K

    def translations(self) -> np.ndarray:
        """(K^2, 2) float64 translations, in the frame `self.frame`."""
        return grid_translations(self.K, self.width)
