"""The training-side running mean: `RunningMean`, the mean over the last `window` values (the runner's
running training success over the last 50 episodes). Host-side only.

Learning-curve statistics (nAUC, steps to a threshold, mean and SEM over seeds) live in
`symmgrid_mjx.study.analysis`.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence

import numpy as np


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
