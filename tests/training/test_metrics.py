"""The runner's running mean over the last `window` values (learning-curve statistics: tests/study)."""

from __future__ import annotations

import math

import pytest

from symmgrid_mjx.training import metrics as m


def test_running_mean_last_window() -> None:
    rm = m.RunningMean(3)
    assert math.isnan(rm.value) and len(rm) == 0
    assert rm.add(1, 1, 0) == pytest.approx(2 / 3) and rm.add(0, 0) == 0.0 and len(rm) == 3
    assert rm.values == [0.0, 0.0, 0.0]
    resumed = m.RunningMean(2, [1, 0, 1])  # a checkpoint's values: only the last `window` are kept
    assert resumed.values == [0.0, 1.0] and resumed.value == 0.5
    with pytest.raises(ValueError, match="window=0"):
        m.RunningMean(0)
