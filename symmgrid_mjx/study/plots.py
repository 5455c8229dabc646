"""Figures of the K x width pre-study: the K x W heatmap of a summary value (the nAUC ratio vs K=1 by
default, its CI beneath) and the seed-mean eval-success curves per W with SEM bands (a reset-free task: a
row per direction and one of training success beneath). PNGs, written
atomically (temp file in the same folder, then os.replace); matplotlib's Agg backend."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from symmgrid_mjx import fileio
from symmgrid_mjx.study.analysis import SERL_RESET_S, RunCurve, as_curve, find_row, robot_minutes

# value -> (colour-bar label, how the cell's second line is made: "ci" from _lo/_hi keys, or "sem")
HEATMAP_VALUES: dict[str, tuple[str, str]] = {
    "nauc_ratio": ("nAUC ratio vs K=1 (standard form)", "ci"),
    "nauc_paper_ratio": ("nAUC ratio vs K=1 (paper form)", ""),
    "nauc_standard_mean": ("nAUC (standard form)", "sem"),
    "nauc_paper": ("nAUC (paper form)", ""),
    "steps_to_threshold_mean": ("env steps to threshold", "sem"),
    "robot_minutes_to_threshold_mean": ("robot minutes to threshold", "sem"),
    "final_success_mean": ("final eval success", "sem"),
}
CURVE_X = {"env_steps": "env steps", "learner_steps": "learner steps", "robot_minutes": "robot-equivalent minutes"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path, dpi: int) -> Path:
    plt = _pyplot()
    try:
        return fileio.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    finally:
        plt.close(fig)


def _check_dpi(dpi: int, figsize: tuple[float, float] | None) -> None:
    if isinstance(dpi, bool) or not isinstance(dpi, int) or dpi < 10:
        raise ValueError(f"dpi={dpi!r} is invalid; allowed: an integer >= 10")
    if figsize is not None and not (len(figsize) == 2 and all(math.isfinite(v) and v > 0 for v in figsize)):
        raise ValueError(f"figsize={figsize!r} is invalid; allowed: (width, height) in inches, both > 0")


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def heatmap(rows: Sequence[Mapping[str, Any]], path: str | Path, value: str = "nauc_ratio",
            figsize: tuple[float, float] | None = None, dpi: int = 120, title: str | None = None) -> Path:
    """K (rows) x W (columns) heatmap PNG of a summary value, annotated per cell with the value and, below
    it, its CI (ratios) or ± SEM (means); cells without a value read "n/a". Ratios use a diverging map
    centred on 1. Returns the path."""
    if value not in HEATMAP_VALUES:
        raise ValueError(f"value={value!r} is invalid; allowed: {', '.join(HEATMAP_VALUES)}")
    if not rows:
        raise ValueError("heatmap: no rows; allowed: a non-empty list of summary rows")
    _check_dpi(dpi, figsize)
    plt = _pyplot()
    import matplotlib
    from matplotlib.colors import Normalize

    ks = sorted({int(r["K"]) for r in rows})
    ws = sorted({round(float(r["width"]), 9) for r in rows})
    grid = np.full((len(ks), len(ws)), np.nan)
    for i, K in enumerate(ks):
        for j, w in enumerate(ws):
            r = find_row(rows, K, w)
            if r is not None and r.get(value) is not None and math.isfinite(r[value]):
                grid[i, j] = r[value]
    label, second = HEATMAP_VALUES[value]
    if "threshold" in value:
        label = label.replace("threshold", f"{100 * float(rows[0]['threshold']):g}% eval success")
    fmt = (lambda v: f"{v:.2f}") if value.endswith("_ratio") else _fmt
    finite = grid[np.isfinite(grid)]
    if value.endswith("_ratio"):
        d = float(np.max(np.abs(finite - 1.0))) if finite.size else 0.0
        d = d if d > 0 else 0.1
        cmap, norm = matplotlib.colormaps["RdBu"], Normalize(1.0 - d, 1.0 + d)
    else:
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        cmap, norm = matplotlib.colormaps["viridis"], Normalize(lo, hi if hi > lo else lo + 1.0)
    cmap = cmap.with_extremes(bad="0.85")
    fig, ax = plt.subplots(figsize=figsize or (1.9 * len(ws) + 2.6, 0.95 * len(ks) + 1.6))
    im = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, norm=norm, aspect="auto")
    for i, K in enumerate(ks):
        for j, w in enumerate(ws):
            r = find_row(rows, K, w)
            v = grid[i, j]
            if not np.isfinite(v):
                ax.text(j, i, "n/a", ha="center", va="center", fontsize=9, color="0.3")
                continue
            text = fmt(v)
            if second == "ci" and r.get(f"{value}_lo") is not None:
                text += f"\n[{fmt(r[f'{value}_lo'])}, {fmt(r[f'{value}_hi'])}]"
            elif second == "ci" and K == 1:
                text += "\n(baseline)"
            elif second == "sem" and r.get(value.replace("_mean", "_sem")) is not None:
                text += f"\n± {_fmt(r[value.replace('_mean', '_sem')])}"
            if "threshold" in value:
                text += f"\n({r['n_reached']}/{r['n_seeds']} reached)"
            rgb = np.asarray(cmap(norm(v)))[:3]
            ax.text(j, i, text, ha="center", va="center", fontsize=8,
                    color="black" if float(rgb @ [0.299, 0.587, 0.114]) > 0.5 else "white")
    ax.set_xticks(range(len(ws)), [f"{w:g}" for w in ws])
    ax.set_yticks(range(len(ks)), [str(K) for K in ks])
    ax.set_xlabel("workspace width W (m)")
    ax.set_ylabel("K (grid per axis)")
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title(title or label, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi)


def _x(c: RunCurve, x: str, reset_s: float) -> np.ndarray:
    if x == "robot_minutes":
        return np.array([robot_minutes(s, e, reset_s) for s, e in zip(c.env_steps, c.episodes, strict=True)])
    return getattr(c, x)


def _mean_band(xs: list[np.ndarray], ys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds interpolated onto the union of their x samples inside the common range; mean, SEM (0 for one)."""
    lo, hi = max(x[0] for x in xs), min(x[-1] for x in xs)
    grid = np.unique(np.concatenate([x[(x >= lo) & (x <= hi)] for x in xs]))
    if grid.size == 0:
        grid = np.array([lo])
    v = np.stack([np.interp(grid, x, y) for x, y in zip(xs, ys, strict=True)])
    sem = v.std(axis=0, ddof=1) / math.sqrt(len(xs)) if len(xs) > 1 else np.zeros(grid.size)
    return grid, v.mean(axis=0), sem


def _panels(cs: list[RunCurve], x: str, reset_s: float, train_threshold: float | None
            ) -> list[tuple[str, Callable[[RunCurve], tuple[np.ndarray, np.ndarray]], float | None]]:
    """The rows of panels: (y label, a run's (x, y), the dashed line or None). Eval success first; then each
    policy's own eval success where every run has it; then the training success where every run has it
    (its x: env steps or robot minutes; no learner steps are logged per train row)."""
    dirs = cs[0].directions if all(c.directions == cs[0].directions for c in cs) else ()
    out = [("eval success (mean of directions)" if dirs else "eval success (seed mean ± SEM)",
            lambda c: (_x(c, x, reset_s), c.success), None)]
    out += [(f"{d} eval success", lambda c, d=d: (_x(c, x, reset_s), c.direction_success[d]), None) for d in dirs]
    if x != "learner_steps" and all(c.has_train_curve for c in cs):
        def train_xy(c: RunCurve) -> tuple[np.ndarray, np.ndarray]:
            tx = c.train_env_steps if x == "env_steps" else np.array(
                [robot_minutes(s, e, reset_s) for s, e in zip(c.train_env_steps, c.train_episodes, strict=True)])
            return tx, c.train_success

        out.append(("training success (last 50 ep.)", train_xy, train_threshold))
    return out


def curves(runs: Iterable[RunCurve | Mapping[str, Any]], path: str | Path, x: str = "env_steps",
           threshold: float | None = 0.9, reset_s: float = SERL_RESET_S,
           figsize: tuple[float, float] | None = None, dpi: int = 110, title: str | None = None,
           train_threshold: float | None = None) -> Path:
    """One panel per W, one line per K: seed-mean eval success with ± SEM bands against `x` (env_steps,
    learner_steps or robot_minutes, the last with `reset_s` per episode); a dashed line at `threshold`.
    Runs with per-direction eval curves (a reset-free task's policies) add a row of panels per direction;
    runs with training curves a row of training success (dashed at `train_threshold`; not against learner
    steps). Returns the path."""
    if x not in CURVE_X:
        raise ValueError(f"x={x!r} is invalid; allowed: {', '.join(CURVE_X)}")
    cs = [as_curve(r) for r in runs]
    if not cs:
        raise ValueError("curves: no runs; allowed: a non-empty list of runs")
    _check_dpi(dpi, figsize)
    if train_threshold is not None and not (math.isfinite(train_threshold) and 0 < train_threshold <= 1):
        raise ValueError(f"train_threshold={train_threshold!r} is invalid; allowed: 0 < train_threshold <= 1, or None")
    plt = _pyplot()
    ws = sorted({round(c.width, 9) for c in cs})
    ks = sorted({c.K for c in cs})
    panels = _panels(cs, x, reset_s, train_threshold)
    size = figsize or (4.2 * len(ws) + 0.6, 3.6 if len(panels) == 1 else 2.8 * len(panels) + 0.6)
    fig, axes = plt.subplots(len(panels), len(ws), figsize=size, sharey=True, squeeze=False)
    for row, (ylabel, xy, line) in enumerate(panels):
        for ax, w in zip(axes[row], ws, strict=True):
            for i, K in enumerate(ks):
                group = [c for c in cs if c.K == K and round(c.width, 9) == w]
                if not group:
                    continue
                grid, m, sem = _mean_band(*zip(*(xy(c) for c in group), strict=True))
                color = f"C{i % 10}"
                ax.plot(grid, m, color=color, lw=1.5,
                        label=f"K={K}" + (" (SERL)" if K == 1 else "") + f", n={len(group)}")
                ax.fill_between(grid, m - sem, m + sem, color=color, alpha=0.2, lw=0)
            line = threshold if row == 0 else line
            if line is not None:
                ax.axhline(line, color="0.5", lw=0.8, ls="--")
            if row == 0:
                ax.set_title(f"W = {w:g} m" + ("; seed mean ± SEM" if len(panels) > 1 else ""), fontsize=10)
                ax.legend(fontsize=8, loc="lower right")
            ax.set_xlabel(CURVE_X[x])
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[row][0].set_ylabel(ylabel, **({"fontsize": 9} if len(panels) > 1 else {}))
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path, dpi)
