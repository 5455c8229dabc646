"""Metrics on hand-computed curves: nAUC and its ratio, threshold crossing, mean/SEM, running mean."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symmgrid_mjx.training import metrics as m


def test_nauc_hand_computed() -> None:
    x, y = [0, 10, 20, 40], [0.0, 0.5, 1.0, 1.0]
    # trapezoids: 10*0.25 + 10*0.75 + 20*1.0 = 30 over span 40 -> 0.75
    assert m.nauc(x, y) == pytest.approx(0.75)
    # sub-interval [5, 30]: y(5)=0.25, y(30)=1 -> 5*(0.25+0.5)/2 + 10*0.75 + 10*1 = 19.375 over 25
    assert m.nauc(x, y, 5, 30) == pytest.approx(19.375 / 25)
    assert m.nauc([100, 200], [1.0, 1.0]) == pytest.approx(1.0)  # span, not x_end, normalises
    assert m.nauc(x, [0.0, 0.0, 0.0, 0.0]) == 0.0
    with pytest.raises(ValueError, match="outside"):
        m.nauc(x, y, 0, 50)
    with pytest.raises(ValueError, match="x_end > x0"):
        m.nauc(x, y, 10, 10)


def test_reference_form_differs() -> None:
    x, y = [10, 20], [0.2, 0.4]
    assert m.nauc(x, y) == pytest.approx(0.3)
    assert m.nauc_reference_form(x, y) == pytest.approx(3.0 / (20 * 0.4))


def test_nauc_ratio() -> None:
    xa, ya = [0, 10], [0.0, 1.0]  # nAUC 0.5
    xb, yb = [0, 5, 10], [0.0, 0.25, 0.5]  # nAUC 0.25
    assert m.nauc_ratio(xa, ya, xb, yb) == pytest.approx(2.0)
    assert m.nauc_ratio(xa, ya, [0, 20], [0.0, 0.0]) == math.inf
    assert math.isnan(m.nauc_ratio([0, 1], [0, 0], [0, 1], [0, 0]))
    # default window is the overlap [0, 10] even when b runs longer
    assert m.nauc_ratio(xa, ya, [0, 10, 20], [0.0, 0.5, 1.0]) == pytest.approx(2.0)


def test_threshold_crossing() -> None:
    steps, succ = [0, 100, 200, 300], [0.0, 0.6, 0.95, 0.8]
    assert m.steps_to_threshold(steps, succ, 0.9) == 200.0
    assert m.steps_to_threshold(steps, succ, 0.9, interpolate=True) == pytest.approx(100 + 100 * 0.3 / 0.35)
    assert m.time_to_threshold([0.0, 1.5, 3.0, 4.5], succ, 0.6) == 1.5  # ">=" counts
    assert m.steps_to_threshold(steps, succ, 0.99) is None
    assert m.x_at_threshold([5, 6], [1.0, 1.0], 0.9, interpolate=True) == 5.0


def test_mean_sem() -> None:
    mean, sem = m.mean_sem([1.0, 2.0, 3.0, 6.0])
    assert float(mean) == 3.0
    assert float(sem) == pytest.approx(math.sqrt(14 / 3) / 2)  # std ddof=1 = sqrt(14/3), n=4
    mean1, sem1 = m.mean_sem([0.7])
    assert float(mean1) == 0.7 and math.isnan(float(sem1))  # one seed: SEM undefined -> NaN
    curves = np.array([[0.0, 0.5], [1.0, 1.5]])  # seeds x points
    mean2, sem2 = m.mean_sem(curves, axis=0)
    np.testing.assert_allclose(mean2, [0.5, 1.0])
    np.testing.assert_allclose(sem2, [0.5, 0.5])  # std ddof=1 of two values d apart = d/sqrt2; /sqrt2
    mean3, sem3 = m.mean_sem([1.0, np.nan, 3.0], omit_nan=True)
    assert float(mean3) == 2.0 and float(sem3) == pytest.approx(1.0)
    assert math.isnan(float(m.mean_sem([1.0, np.nan])[0]))


def test_curves_mean_sem_interpolates_on_grid() -> None:
    mean, sem = m.curves_mean_sem([[0, 10], [0, 20]], [[0.0, 1.0], [0.0, 1.0]], [0, 10, 20])
    np.testing.assert_allclose(mean, [0.0, 0.75, 1.0])  # seed 1 at 10 -> 1.0, seed 2 -> 0.5
    assert math.isnan(sem[2])  # only one seed covers x=20


def test_running_mean_last_50() -> None:
    v = np.r_[np.zeros(50), np.ones(50)]
    r = m.running_mean(v, 50)
    assert r[0] == 0.0 and r[49] == 0.0 and r[74] == pytest.approx(25 / 50) and r[99] == 1.0
    np.testing.assert_allclose(m.running_mean([1, 0, 1], 2), [1.0, 0.5, 0.5])
    rm = m.RunningMean(3)
    assert math.isnan(rm.value)
    assert rm.add(1, 1, 0) == pytest.approx(2 / 3) and rm.add(0, 0) == 0.0 and len(rm) == 3
    with pytest.raises(ValueError, match="window=0"):
        m.running_mean([1.0], 0)
