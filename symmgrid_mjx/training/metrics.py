"""Learning-curve metrics: nAUC (standard form) and nAUC ratio, steps/time to a success threshold,
mean and SEM across seeds, and the running mean over the last 50 episodes. Host-side NumPy only.

Conventions (stated here once):
- nAUC = trapezoid of y over [x0, x_end] / ((x_end - x0) * y_max) with y_max = 1.0 (success rates).
  The curve is linearly interpolated at x0 and x_end when they fall between samples; [x0, x_end] must
  lie inside the sampled x range. The SymmGrid reference divided by x_end * max(y) instead:
  `nauc_reference_form` reproduces it for comparison only; report `nauc`.
- threshold crossing: the first sample with y >= threshold (no interpolation by default; with
  `interpolate=True` the x where the segment into that sample reaches the threshold); None if never.
- SEM = std(ddof=1) / sqrt(n); for a single seed the SEM is undefined and returned as NaN.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence

import numpy as np

ArrayLike = Sequence[float] | np.ndarray


def _curve(x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 1 or x.shape != y.shape or x.size < 1:
        raise ValueError(f"x and y must be 1-D of equal non-zero length; got {x.shape} and {y.shape}")
    if np.any(np.diff(x) < 0):
        raise ValueError("x must be non-decreasing")
    return x, y


def nauc(
    x: ArrayLike, y: ArrayLike, x0: float | None = None, x_end: float | None = None, y_max: float = 1.0
) -> float:
    """Standard normalised area under the curve over [x0, x_end] (defaults: first and last x)."""
    x, y = _curve(x, y)
    x0 = float(x[0]) if x0 is None else float(x0)
    x_end = float(x[-1]) if x_end is None else float(x_end)
    if not x_end > x0:
        raise ValueError(f"need x_end > x0; got x0={x0}, x_end={x_end}")
    if x0 < x[0] or x_end > x[-1]:
        raise ValueError(f"[x0, x_end]=[{x0}, {x_end}] outside the sampled range [{x[0]}, {x[-1]}]")
    inside = (x > x0) & (x < x_end)
    xs = np.concatenate([[x0], x[inside], [x_end]])
    ys = np.interp(xs, x, y)
    area = float(np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2.0))
    return area / ((x_end - x0) * y_max)


def nauc_ratio(
    x_a: ArrayLike, y_a: ArrayLike, x_b: ArrayLike, y_b: ArrayLike,
    x0: float | None = None, x_end: float | None = None,
) -> float:
    """nAUC(a) / nAUC(b) over a common [x0, x_end] (default: the overlap of both x ranges).
    Returns inf if only b's nAUC is 0 and NaN if both are."""
    xa, xb = np.asarray(x_a, np.float64), np.asarray(x_b, np.float64)
    x0 = max(xa[0], xb[0]) if x0 is None else x0
    x_end = min(xa[-1], xb[-1]) if x_end is None else x_end
    a, b = nauc(x_a, y_a, x0, x_end), nauc(x_b, y_b, x0, x_end)
    if b == 0.0:
        return math.nan if a == 0.0 else math.inf
    return a / b


def nauc_reference_form(x: ArrayLike, y: ArrayLike) -> float:
    """The SymmGrid reference's variant, trapezoid over the samples / (x_end * max(y)). Not standard."""
    x, y = _curve(x, y)
    area = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))
    denom = float(x[-1]) * float(np.max(y))
    return math.nan if denom == 0 else area / denom


def x_at_threshold(
    x: ArrayLike, y: ArrayLike, threshold: float = 0.9, interpolate: bool = False
) -> float | None:
    """First x where y >= threshold (see module docstring); None if never reached."""
    x, y = _curve(x, y)
    hits = np.nonzero(y >= threshold)[0]
    if hits.size == 0:
        return None
    i = int(hits[0])
    if not interpolate or i == 0:
        return float(x[i])
    frac = (threshold - y[i - 1]) / (y[i] - y[i - 1])
    return float(x[i - 1] + frac * (x[i] - x[i - 1]))


def steps_to_threshold(
    steps: ArrayLike, success: ArrayLike, threshold: float = 0.9, interpolate: bool = False
) -> float | None:
    """Environment steps at which the success curve first reaches `threshold`; None if never."""
    return x_at_threshold(steps, success, threshold, interpolate)


def time_to_threshold(
    times: ArrayLike, success: ArrayLike, threshold: float = 0.9, interpolate: bool = False
) -> float | None:
    """Wall-clock (same unit as `times`) at which the success curve first reaches `threshold`."""
    return x_at_threshold(times, success, threshold, interpolate)


def mean_sem(values: ArrayLike, axis: int = 0, omit_nan: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error (ddof=1) across seeds along `axis`; SEM is NaN where n < 2.

    `omit_nan=True` ignores NaN entries (e.g. seeds that never reached a threshold, passed as NaN).
    Scalars come back as 0-d arrays (use float())."""
    v = np.asarray(values, np.float64)
    if v.ndim == 0:
        v = v[None]
    mask = ~np.isnan(v) if omit_nan else np.ones(v.shape, bool)
    n = np.sum(mask, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.sum(np.where(mask, v, 0.0), axis=axis) / n
        dev = np.where(mask, v - np.expand_dims(mean, axis), 0.0)
        var = np.sum(dev**2, axis=axis) / (n - 1)
    sem = np.where(n >= 2, np.sqrt(var) / np.sqrt(np.maximum(n, 1)), np.nan)
    return np.asarray(mean), np.asarray(sem)


def curves_mean_sem(
    xs: Sequence[ArrayLike], ys: Sequence[ArrayLike], grid: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate each seed's curve onto `grid` (inside its own x range, else NaN) and take the
    per-point mean and SEM over the seeds that cover that point (for SEM bands)."""
    grid = np.asarray(grid, np.float64)
    rows = []
    for x, y in zip(xs, ys, strict=True):
        x, y = _curve(x, y)
        r = np.interp(grid, x, y)
        rows.append(np.where((grid >= x[0]) & (grid <= x[-1]), r, np.nan))
    return mean_sem(np.stack(rows), axis=0, omit_nan=True)


def running_mean(values: ArrayLike, window: int = 50) -> np.ndarray:
    """Trailing mean over the last min(i + 1, window) values at each index i (training success)."""
    if window < 1:
        raise ValueError(f"window={window} invalid; allowed: >= 1")
    v = np.asarray(values, np.float64)
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(1, v.size + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


class RunningMean:
    """Streaming mean over the last `window` values (e.g. episode successes on the host)."""

    def __init__(self, window: int = 50, values: Sequence[float] = ()) -> None:
        if window < 1:
            raise ValueError(f"window={window} is invalid; allowed: >= 1")
        self._buf: collections.deque[float] = collections.deque((float(v) for v in values), maxlen=window)

    def add(self, *values: float) -> float:
        self._buf.extend(float(v) for v in values)
        return self.value

    @property
    def values(self) -> list[float]:
        """The values in the window, oldest first (what a checkpoint stores to resume the mean)."""
        return list(self._buf)

    @property
    def value(self) -> float:
        return float(np.mean(self._buf)) if self._buf else math.nan

    def __len__(self) -> int:
        return len(self._buf)
