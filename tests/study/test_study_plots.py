"""The pre-study's figures: the K x W heatmap and the per-W curves write readable PNGs of the expected size,
atomically, and refuse bad arguments with one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from symmgrid_mjx.study import analysis as an
from symmgrid_mjx.study import plots


def _runs() -> list[an.RunCurve]:
    steps = np.array([0, 1000, 2000, 3000, 4000.0])
    runs = []
    for K in (1, 3, 9):
        for W in (0.1, 0.175, 0.3):
            for seed in range(3):
                y = np.clip(steps / 4000 * (0.6 + 0.1 * K ** 0.5 + 0.05 * seed), 0, 1)
                runs.append(an.RunCurve(K=K, width=W, seed=seed, env_steps=steps, learner_steps=steps / 4,
                                         success=y, episodes=steps / 50))
    return runs


def _read(path) -> Image.Image:
    with Image.open(path) as im:
        im.load()
        return im


@pytest.mark.parametrize("value", list(plots.HEATMAP_VALUES))
def test_heatmap_values(tmp_path, value) -> None:
    rows = an.summarize(_runs(), n_boot=200)
    path = plots.heatmap(rows, tmp_path / f"{value}.png", value=value, figsize=(6, 4), dpi=50)
    im = _read(path)
    assert im.format == "PNG" and im.size == (300, 200)
    assert np.asarray(im.convert("L")).std() > 0  # not a blank image


def test_heatmap_missing_cells_and_default_size(tmp_path) -> None:
    rows = an.summarize([c for c in _runs() if not (c.K == 1 and c.width == 0.3)], n_boot=100)
    path = plots.heatmap(rows, tmp_path / "h.png", dpi=40)
    w, h = _read(path).size
    assert w > h > 0 and path.stat().st_size > 1000
    import matplotlib.image

    assert matplotlib.image.imread(path).shape[:2] == (h, w)
    assert [p.name for p in tmp_path.iterdir()] == ["h.png"]  # written atomically, no temp file left


@pytest.mark.parametrize("x", list(plots.CURVE_X))
def test_curves(tmp_path, x) -> None:
    path = plots.curves(_runs(), tmp_path / "c.png", x=x, figsize=(9, 3), dpi=40, title="t")
    im = _read(path)
    assert im.size == (360, 120) and np.asarray(im.convert("L")).std() > 0


def test_curves_one_seed_and_overwrite(tmp_path) -> None:
    run = _runs()[0]
    path = tmp_path / "c.png"
    path.write_bytes(b"old")
    plots.curves([run.to_dict()], path, figsize=(4, 3), dpi=30, threshold=None)
    assert _read(path).size == (120, 90)


def _relocation_runs() -> list[an.RunCurve]:
    ts = np.arange(100, 4001, 100.0)
    return [an.RunCurve(**{**c.to_dict(), "direction_success": {"forward": c.success, "backward": c.success / 2},
                           "success": c.success * 0.75}, train_env_steps=ts,
                        train_success=np.clip(ts / 4000 * c.K ** 0.3, 0, 1), train_episodes=ts / 20)
            for c in _runs() if c.width != 0.1]


@pytest.mark.parametrize("x", list(plots.CURVE_X))
def test_curves_with_directions_and_training(tmp_path, x) -> None:
    """A row of panels per direction and, except against learner steps, one of training success."""
    runs = _relocation_runs()
    plots.curves(_runs(), tmp_path / "one.png", x=x, dpi=30)
    path = plots.curves(runs, tmp_path / "c.png", x=x, dpi=30, train_threshold=0.6)
    rows = 3 if x == "learner_steps" else 4
    w1, h1 = _read(tmp_path / "one.png").size
    w, h = _read(path).size
    assert h == pytest.approx(30 * (2.8 * rows + 0.6), abs=2) and h1 == pytest.approx(30 * 3.6, abs=2)
    assert w == pytest.approx(30 * (4.2 * 2 + 0.6), abs=2)  # the two widths of these runs
    im = np.asarray(_read(path).convert("L"), np.float64)
    band = im[int(h * (rows - 1) / rows) + 10:, :]  # the last row of panels is drawn, not blank
    assert band.std() > 0


@pytest.mark.parametrize(("call", "match"), [
    (lambda p: plots.heatmap([], p), "no rows"),
    (lambda p: plots.heatmap([{"K": 1}], p, value="nope"), "value='nope' is invalid; allowed: nauc_ratio"),
    (lambda p: plots.curves([], p), "no runs"),
    (lambda p: plots.curves(_runs(), p, x="wall_s"), "x='wall_s' is invalid; allowed: env_steps"),
    (lambda p: plots.curves(_runs(), p, dpi=0), "dpi=0 is invalid"),
    (lambda p: plots.curves(_runs(), p, figsize=(0, 3)), r"figsize=\(0, 3\) is invalid"),
    (lambda p: plots.curves(_runs(), p, train_threshold=1.5), "train_threshold=1.5 is invalid"),
])
def test_errors(tmp_path, call, match) -> None:
    with pytest.raises(ValueError, match=match) as e:
        call(tmp_path / "x.png")
    assert "\n" not in str(e.value)
    assert not list(tmp_path.iterdir())
