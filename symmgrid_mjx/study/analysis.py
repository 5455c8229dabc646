"""Analysis of the K x width pre-study: the run data model (`RunCurve`), both nAUC forms, steps and
robot-equivalent minutes to a success threshold, mean and SEM over seeds (of values, and of curves on a
grid), the bootstrap CI of the nAUC ratio, one summary row per (K, W), the paper's numbers for a side-by-side,
and the CSV/JSON/markdown tables. NumPy only.

A reset-free task (object relocation: a forward and a backward policy per run) adds, where its runs have
them, per-direction eval curves and the training-success curve; its rows then gain the final eval success
per direction and the env steps to the task's training-success threshold (`TRAIN_CRITERIA`: relocation 60%,
as the paper). Runs without them (peg, cable) give the rows they always gave.

Conventions:
- nAUC, standard form (the one to report): trapezoid of the success curve over [x0, x_end] in env steps,
  divided by (x_end - x0) * 1.0; one value per seed.
- nAUC, paper form (for comparing with the paper's ratios only): the authors' script's trapezoid of the
  seed-mean curve over learner steps divided by x_end * max(y).
- Learner steps = critic updates / critic_actor_ratio (one per actor update, SERL's `update_steps`).
- SEM = std(ddof=1) / sqrt(n); 0.0 for n = 1; None for n = 0 (NaN in arrays).
- A threshold is reached at the first eval point with success >= threshold (no interpolation); a
  training-success threshold at the first train row whose running success (last 50 episodes) >= it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from symmgrid_mjx import fileio

ArrayLike = Sequence[float] | np.ndarray

CONTROL_HZ = 10.0  # SERL's env rate: one env step = 0.1 s of robot time

# SERL's reset time per peg-insertion episode, from the sleeps and interpolated moves of rail-berkeley/serl
# cd5f7e7, serl_robot_infra/franka_env/envs/:
#   peg_env/franka_peg_insert.py go_to_rest: time.sleep(0.5) (l.24)                                 0.5 s
#     interpolate_move(z + 0.10, timeout=1): int(1 * 10) = 10 poses x sleep(1/10) (l.30; franka_env l.279-284) 1.0 s
#   franka_env.py go_to_rest: time.sleep(0.5) after update_param PRECISION (l.294-295)                0.5 s
#     interpolate_move(reset_pose, timeout=1.5): int(1.5 * 10) = 15 poses x sleep(1/10) (l.314/317)  1.5 s
# = 3.5 s. Excluded: HTTP latency, the one-off 0.6 s gripper close on the first reset (l.396; GripperCloseEnv
# sends 0 afterwards, so it never toggles), the joint reset every 200 resets (l.106, 328: sleep 0.5 plus a
# blocking /jointreset), and any human intervention. Cable routing's go_to_rest has the same sleeps (3.5 s), and
# so has bin relocation's (bin_relocation_env/franka_bin_relocation.py:139-158: sleep 0.5, the 0.05 m lift in 1 s,
# then FrankaEnv.go_to_rest), plus 0.6 s (franka_env.py:403-404) when the gripper is closed and must open: never
# after a success (the ball released), so a reset-free run's robot minutes are low by at most 0.6 s per failure.
SERL_RESET_S = 3.5


EVAL_FIELDS = ("env_steps", "learner_steps", "success", "episodes")
TRAIN_FIELDS = ("train_env_steps", "train_success", "train_episodes")
_DIRECTION_NAME = re.compile(r"[a-z][a-z0-9]*")


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: no element-wise ==
class RunCurve:
    """One run's evaluation curve: K, width (m), seed, and per eval point the env steps, learner steps
    (critic updates / critic_actor_ratio), eval success in [0, 1], cumulative training episodes and, where
    recorded, the wall-clock since the run's program started (compile included), seconds.

    Where the run has them: `direction_success`, per policy of a reset-free task (name -> eval success at
    the same eval points; `success` is then their mean, as the runner logs it), and the training-success
    curve: per train row the env steps, the running training success (mean over the last 50 training
    episodes, every direction) and the cumulative training episodes (all three, or none)."""

    K: int
    width: float
    seed: int
    env_steps: np.ndarray
    learner_steps: np.ndarray
    success: np.ndarray
    episodes: np.ndarray
    wall_s: np.ndarray | None = None
    direction_success: Mapping[str, np.ndarray] | None = None
    train_env_steps: np.ndarray | None = None
    train_success: np.ndarray | None = None
    train_episodes: np.ndarray | None = None

    def __post_init__(self) -> None:
        if isinstance(self.K, bool) or not isinstance(self.K, int | np.integer) or self.K < 1:
            raise ValueError(f"K={self.K!r} is invalid; allowed: an integer >= 1")
        if not (isinstance(self.width, int | float | np.floating) and math.isfinite(self.width) and self.width > 0):
            raise ValueError(f"width={self.width!r} is invalid; allowed: a finite number > 0 (m)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"seed={self.seed!r} is invalid; allowed: an integer")
        object.__setattr__(self, "K", int(self.K))
        object.__setattr__(self, "width", float(self.width))
        object.__setattr__(self, "seed", int(self.seed))
        self._set_curve(EVAL_FIELDS + (("wall_s",) if self.wall_s is not None else ()), "env_steps")
        _check_success(self.success, self.label)
        self._set_directions()
        given = [name for name in TRAIN_FIELDS if getattr(self, name) is not None]
        if given and len(given) < len(TRAIN_FIELDS):
            raise ValueError(f"{self.label}: the training curve has {', '.join(given)} only; allowed: all of "
                             f"{', '.join(TRAIN_FIELDS)}, or none")
        if given:
            self._set_curve(TRAIN_FIELDS, "train_env_steps")
            _check_success(self.train_success, f"{self.label} train_success")

    def _set_curve(self, names: Sequence[str], lead: str) -> None:
        """Arrays of one curve: non-empty, finite, equal lengths; all but the success rates non-decreasing
        and >= 0."""
        n = None
        for name in names:
            a = _array(getattr(self, name), f"{self.label} {name}")
            if n is not None and a.size != n:
                raise ValueError(f"{self.label}: {name} has {a.size} points but {lead} has {n}; "
                                 "allowed: equal lengths")
            n = a.size
            if not name.endswith("success") and np.any(np.diff(a) < 0):
                raise ValueError(f"{self.label}: {name} decreases; allowed: non-decreasing values")
            if not name.endswith("success") and a[0] < 0:
                raise ValueError(f"{self.label}: {name}[0]={a[0]:g}; allowed: >= 0")
            object.__setattr__(self, name, a)

    def _set_directions(self) -> None:
        d = self.direction_success
        if d is None:
            return
        if not isinstance(d, Mapping) or not d:
            raise ValueError(f"{self.label}: direction_success={d!r} is invalid; allowed: a non-empty mapping "
                             "direction name -> eval success, or None")
        out = {}
        for name, v in d.items():
            if not (isinstance(name, str) and _DIRECTION_NAME.fullmatch(name)):
                raise ValueError(f"{self.label}: direction name {name!r} is invalid; allowed: lower-case letters "
                                 "and digits, starting with a letter (e.g. forward)")
            a = _array(v, f"{self.label} direction_success[{name!r}]")
            if a.size != self.env_steps.size:
                raise ValueError(f"{self.label}: direction_success[{name!r}] has {a.size} points but env_steps has "
                                 f"{self.env_steps.size}; allowed: equal lengths")
            _check_success(a, f"{self.label} direction_success[{name!r}]")
            out[name] = a
        object.__setattr__(self, "direction_success", out)

    @property
    def label(self) -> str:
        return f"run K={self.K} W={self.width} seed={self.seed}"

    @property
    def directions(self) -> tuple[str, ...]:
        """The policies' names with an eval curve of their own (a reset-free task's), in order; () if none."""
        return tuple(self.direction_success or ())

    @property
    def has_train_curve(self) -> bool:
        return self.train_env_steps is not None

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> RunCurve:
        """From a dict with the field names as keys (e.g. a JSON record); the optional fields may be absent."""
        optional = {"wall_s", "direction_success", *TRAIN_FIELDS}
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in d and f.name not in optional]
        if missing:
            raise ValueError(f"run record lacks {', '.join(missing)}; allowed: a mapping with "
                             f"{', '.join(f.name for f in dataclasses.fields(cls) if f.name not in optional)} "
                             f"(optional: {', '.join(sorted(optional))})")
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})

    def to_dict(self) -> dict[str, Any]:
        """The record `from_mapping` reads back; optional fields only where the run has them."""
        keys = EVAL_FIELDS + (("wall_s",) if self.wall_s is not None else ())
        keys += TRAIN_FIELDS if self.has_train_curve else ()
        out = {"K": self.K, "width": self.width, "seed": self.seed, **{k: getattr(self, k).tolist() for k in keys}}
        if self.direction_success is not None:
            out["direction_success"] = {k: v.tolist() for k, v in self.direction_success.items()}
        return out


def as_curve(run: RunCurve | Mapping[str, Any]) -> RunCurve:
    """An `RunCurve` as is, or one built from a mapping."""
    return run if isinstance(run, RunCurve) else RunCurve.from_mapping(run)


def _array(v: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(v, np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} has shape {a.shape}; allowed: a non-empty 1-D array")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf at index {int(np.argmin(np.isfinite(a)))}; allowed: finite")
    return a


def _check_success(y: np.ndarray, name: str) -> None:
    if np.any((y < 0) | (y > 1)):
        bad = float(y[(y < 0) | (y > 1)][0])
        raise ValueError(f"{name}: success value {bad:g} is outside [0, 1]; allowed: success rates in [0, 1]")


def _xy(x: ArrayLike, y: ArrayLike, fn: str, min_points: int = 2) -> tuple[np.ndarray, np.ndarray]:
    x, y = _array(x, f"{fn} x"), _array(y, f"{fn} y")
    if x.size != y.size:
        raise ValueError(f"{fn}: x has {x.size} points and y {y.size}; allowed: equal lengths")
    if x.size < min_points:
        raise ValueError(f"{fn}: got {x.size} point(s); allowed: >= {min_points}")
    if np.any(np.diff(x) < 0):
        raise ValueError(f"{fn}: x decreases at index {int(np.argmax(np.diff(x) < 0)) + 1}; allowed: non-decreasing x")
    _check_success(y, fn)
    return x, y


def _trapezoid(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


# ---------------------------------------------------------------------------------------------------------
# nAUC, thresholds, robot time


def nauc_standard(x: ArrayLike, y: ArrayLike, x0: float | None = None, x_end: float | None = None) -> float:
    """Trapezoid of y over [x0, x_end] / ((x_end - x0) * 1.0), x0/x_end defaulting to the first/last x;
    the curve is interpolated linearly at x0 and x_end where they fall between samples."""
    x, y = _xy(x, y, "nauc_standard")
    x0 = float(x[0]) if x0 is None else float(x0)
    x_end = float(x[-1]) if x_end is None else float(x_end)
    if not (x[0] <= x0 < x_end <= x[-1]):
        raise ValueError(f"nauc_standard: span [{x0:g}, {x_end:g}] is invalid; allowed: "
                         f"x0 < x_end inside the sampled range [{x[0]:g}, {x[-1]:g}]")
    xs = np.concatenate([[x0], x[(x > x0) & (x < x_end)], [x_end]])
    return _trapezoid(xs, np.interp(xs, x, y)) / ((x_end - x0) * 1.0)


def nauc_paper(x: ArrayLike, y_mean: ArrayLike) -> float:
    """The SymmGrid authors' nAUC: trapezoid of the seed-mean curve over its samples / (x_end * max(y)),
    x in learner steps. 0.0 where max(y) == 0. Not the standard form: x0 is not subtracted and the
    normaliser is the curve's own maximum, so a curve peaking early at 0.5 can score like one at 1.0."""
    # lippyRobotics/fractalserl 9f96123, serl_launcher/serl_launcher/utils/nAUC_computation.py: l.34-35 the
    # seed mean (groupby '_step' mean), l.61 x = '_step' (the learner's update_steps, examples/
    # async_peg_insert_drq/async_drq_randomized.py l.244), l.65 trapezoid(y, x), l.66-69 / (x[-1] * max(y)).
    x, y = _xy(x, y_mean, "nauc_paper")
    if x[-1] <= 0:
        raise ValueError(f"nauc_paper: x_end={x[-1]:g}; allowed: x_end > 0 (it is the normaliser)")
    y_max = float(np.max(y))
    return 0.0 if y_max == 0.0 else _trapezoid(x, y) / (float(x[-1]) * y_max)


def seed_mean_curve(xs: Sequence[ArrayLike], ys: Sequence[ArrayLike]) -> tuple[np.ndarray, np.ndarray]:
    """The authors' seed mean: at every x that any seed sampled, the mean y of the seeds sampled there
    (pandas groupby on the exact step, nAUC_computation.py l.34). Identical schedules give the plain mean."""
    if len(xs) == 0 or len(xs) != len(ys):
        raise ValueError(f"seed_mean_curve: got {len(xs)} x and {len(ys)} y arrays; "
                         "allowed: >= 1 of each, equal counts")
    pairs = [_xy(x, y, "seed_mean_curve", min_points=1) for x, y in zip(xs, ys, strict=True)]
    x_all = np.concatenate([p[0] for p in pairs])
    y_all = np.concatenate([p[1] for p in pairs])
    grid, inv = np.unique(x_all, return_inverse=True)
    return grid, np.bincount(inv, weights=y_all) / np.bincount(inv)


def steps_to_threshold(x: ArrayLike, y: ArrayLike, threshold: float = 0.9) -> float | None:
    """The first x whose y >= threshold; None if never reached."""
    i = _crossing(x, y, threshold)
    return None if i is None else float(np.asarray(x, np.float64)[i])


def _crossing(x: ArrayLike, y: ArrayLike, threshold: float) -> int | None:
    if not (math.isfinite(threshold) and 0 < threshold <= 1):
        raise ValueError(f"threshold={threshold!r} is invalid; allowed: 0 < threshold <= 1")
    _, y = _xy(x, y, "steps_to_threshold", min_points=1)
    hits = np.flatnonzero(y >= threshold)
    return int(hits[0]) if hits.size else None


def robot_minutes(env_steps: float, episodes: float, reset_s: float = SERL_RESET_S,
                  control_hz: float = CONTROL_HZ) -> float:
    """Robot-equivalent minutes: env steps at `control_hz` plus `reset_s` per training episode."""
    for name, v in (("env_steps", env_steps), ("episodes", episodes), ("reset_s", reset_s)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}={v!r} is invalid; allowed: a finite number >= 0")
    if not (math.isfinite(control_hz) and control_hz > 0):
        raise ValueError(f"control_hz={control_hz!r} is invalid; allowed: a finite number > 0")
    return float(env_steps) / control_hz / 60.0 + float(episodes) * reset_s / 60.0


def robot_minutes_to_threshold(run: RunCurve | Mapping[str, Any], threshold: float = 0.9,
                               reset_s: float = SERL_RESET_S) -> float | None:
    """Robot-equivalent minutes at the first eval point reaching `threshold` (the episodes run by then
    included); None if never reached. Evaluation episodes are not counted (SERL evaluates apart)."""
    c = as_curve(run)
    i = _crossing(c.env_steps, c.success, threshold)
    return None if i is None else robot_minutes(c.env_steps[i], c.episodes[i], reset_s)


def wallclock_to_threshold(run: RunCurve | Mapping[str, Any], threshold: float = 0.9) -> float | None:
    """Seconds since the run's program started (compile included) at the first eval point reaching
    `threshold`; None if never reached or the curve has no wall-clock."""
    c = as_curve(run)
    i = _crossing(c.env_steps, c.success, threshold)
    return None if i is None or c.wall_s is None else float(c.wall_s[i])


# Per task, a criterion on the running training success (train rows' `train_success`, the mean over the last
# 50 training episodes) besides the eval threshold every task has (the study's, 90%): the paper reports
# object relocation's "60% training success reached at 10,000 env steps (SERL) vs 5,851 (SymmGrid)". Tasks
# without an entry (peg, cable) have no training criterion; their rows stay as they were.


@dataclasses.dataclass(frozen=True)
class TrainCriterion:
    """Env steps to a running training success >= `threshold`, counted only at train rows with at least
    `min_episodes` training episodes (0: the logged running mean as it is, however few episodes it holds)."""

    threshold: float
    min_episodes: int = 0


TRAIN_CRITERIA: dict[str, TrainCriterion] = {"object_relocation": TrainCriterion(threshold=0.6)}


def train_steps_to_threshold(run: RunCurve | Mapping[str, Any], threshold: float = 0.6, min_episodes: int = 0,
                             until: float | None = None) -> float | None:
    """Env steps at the first train row whose running training success >= `threshold` with at least
    `min_episodes` training episodes by then, at or before `until` env steps (default: the whole curve);
    None if never reached."""
    c = as_curve(run)
    i = _train_crossing(c, threshold, min_episodes, until)
    return None if i is None else float(c.train_env_steps[i])


def _train_crossing(c: RunCurve, threshold: float, min_episodes: int, until: float | None) -> int | None:
    if not c.has_train_curve:
        raise ValueError(f"{c.label} has no training-success curve; allowed: a run with train_env_steps, "
                         "train_success and train_episodes (the train rows' env_steps, train_success, episodes)")
    if isinstance(min_episodes, bool) or not isinstance(min_episodes, int | np.integer) or min_episodes < 0:
        raise ValueError(f"min_episodes={min_episodes!r} is invalid; allowed: an integer >= 0")
    if until is not None and not math.isfinite(until):
        raise ValueError(f"until={until!r} is invalid; allowed: a finite number of env steps, or None")
    i = _crossing(c.train_env_steps, np.where(c.train_episodes >= min_episodes, c.train_success, 0.0), threshold)
    return None if i is None or (until is not None and c.train_env_steps[i] > until) else i


# ---------------------------------------------------------------------------------------------------------
# Statistics


def mean_sem(values: Iterable[float | None]) -> tuple[float | None, float | None]:
    """Mean and SEM (ddof=1) of the non-None values; SEM 0.0 for one value; (None, None) for none."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return None, None
    if not np.all(np.isfinite(v)):
        raise ValueError(f"mean_sem: got a non-finite value {v[~np.isfinite(v)][0]}; allowed: finite values")
    sem = 0.0 if v.size == 1 else float(np.std(v, ddof=1) / math.sqrt(v.size))
    return float(np.mean(v)), sem


def curves_mean_sem(xs: Sequence[ArrayLike], ys: Sequence[ArrayLike], grid: ArrayLike
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each seed's curve interpolated linearly onto `grid` (NaN outside its own x range), then per grid point
    the mean and SEM over the seeds that cover it (SEM bands): SEM 0.0 where one seed does, mean and SEM NaN
    where none does."""
    if len(xs) == 0 or len(xs) != len(ys):
        raise ValueError(f"curves_mean_sem: got {len(xs)} x and {len(ys)} y arrays; "
                         "allowed: >= 1 of each, equal counts")
    g = _array(grid, "curves_mean_sem grid")
    rows = []
    for x, y in zip(xs, ys, strict=True):
        x, y = _xy(x, y, "curves_mean_sem", min_points=1)
        rows.append(np.where((g >= x[0]) & (g <= x[-1]), np.interp(g, x, y), np.nan))
    v = np.stack(rows)
    ok = ~np.isnan(v)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok, v, 0.0).sum(axis=0) / n
        var = (np.where(ok, v - mean, 0.0) ** 2).sum(axis=0) / (n - 1)
    sem = np.where(n >= 2, np.sqrt(var) / np.sqrt(np.maximum(n, 1)), np.where(n == 1, 0.0, np.nan))
    return mean, sem


def bootstrap_ratio_ci(a: ArrayLike, b: ArrayLike, n_boot: int = 10_000, level: float = 0.95,
                       seed: int = 0) -> tuple[float, float, float]:
    """mean(a) / mean(b) and its percentile bootstrap interval, resampling each group's seeds with
    replacement independently; returns (ratio, lo, hi). The bounds are order statistics of the resampled
    ratios (lower/higher, no interpolation); a resample whose b-mean is 0 counts as +inf."""
    a, b = _array(a, "bootstrap_ratio_ci a"), _array(b, "bootstrap_ratio_ci b")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int | np.integer) or n_boot < 1:
        raise ValueError(f"n_boot={n_boot!r} is invalid; allowed: an integer >= 1")
    if not (0 < level < 1):
        raise ValueError(f"level={level!r} is invalid; allowed: 0 < level < 1")
    if np.any(a < 0) or np.any(b < 0):
        raise ValueError("bootstrap_ratio_ci: a negative value; allowed: values >= 0 (nAUCs)")
    if float(np.mean(b)) == 0.0:
        raise ValueError("bootstrap_ratio_ci: mean(b) = 0, the ratio is undefined; allowed: a baseline with mean > 0")
    rng = np.random.default_rng(seed)
    ma = a[rng.integers(0, a.size, (n_boot, a.size))].mean(axis=1)
    mb = b[rng.integers(0, b.size, (n_boot, b.size))].mean(axis=1)
    r = np.where(mb > 0, ma / np.where(mb > 0, mb, 1.0), np.inf)
    tail = (1.0 - level) / 2.0
    lo = float(np.quantile(r, tail, method="lower"))
    hi = float(np.quantile(r, 1.0 - tail, method="higher"))
    return float(np.mean(a) / np.mean(b)), lo, hi


# ---------------------------------------------------------------------------------------------------------
# Summary rows

SCALAR_COLUMNS = (
    "K", "width", "n_seeds", "threshold", "reset_s", "span_start", "span_end",
    "steps_to_threshold_mean", "steps_to_threshold_sem", "n_reached",
    "robot_minutes_to_threshold_mean", "robot_minutes_to_threshold_sem",
    "wallclock_to_threshold_s_mean", "wallclock_to_threshold_s_sem",
    "nauc_standard_mean", "nauc_standard_sem", "nauc_ratio", "nauc_ratio_lo", "nauc_ratio_hi", "ci_level",
    "nauc_paper", "nauc_paper_ratio", "final_success_mean", "final_success_sem",
    "success_at_env_steps", "success_at_mean", "success_at_sem",
)
# Only in rows whose runs have them: per direction d (a reset-free task's policies, `RunCurve.direction_success`)
# its final eval success (and at `success_at`), and steps to the training-success threshold (`train_threshold`).
DIRECTION_COLUMNS = ("final_success_{d}_mean", "final_success_{d}_sem", "success_at_{d}_mean", "success_at_{d}_sem")
TRAIN_COLUMNS = ("train_threshold", "train_min_episodes", "train_steps_to_threshold_mean",
                 "train_steps_to_threshold_sem", "train_n_reached")


def scalar_columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The scalar keys the rows have, in table order: SCALAR_COLUMNS, then per direction DIRECTION_COLUMNS,
    then TRAIN_COLUMNS."""
    dirs = list(dict.fromkeys(d for r in rows for d in r.get("directions", ())))
    cols = [*SCALAR_COLUMNS, *(c.format(d=d) for d in dirs for c in DIRECTION_COLUMNS), *TRAIN_COLUMNS]
    return [c for c in cols if any(c in r for r in rows)]


def _key(width: float) -> float:
    return round(float(width), 9)  # widths parsed from text ("0.175") group exactly


def _truncate(c: RunCurve, lo: float, hi: float) -> RunCurve:
    """The eval curve (and per-direction curves) inside [lo, hi]; the training curve as it is."""
    keep = (c.env_steps >= lo) & (c.env_steps <= hi)
    keys = EVAL_FIELDS + (("wall_s",) if c.wall_s is not None else ())
    dirs = None if c.direction_success is None else {d: v[keep] for d, v in c.direction_success.items()}
    return dataclasses.replace(c, **{k: getattr(c, k)[keep] for k in keys}, direction_success=dirs)


def summarize(runs: Iterable[RunCurve | Mapping[str, Any]], threshold: float = 0.9,
              reset_s: float = SERL_RESET_S, budget: float | None = None, success_at: float | None = None,
              n_boot: int = 10_000, level: float = 0.95, bootstrap_seed: int = 0,
              train_threshold: float | None = None, train_min_episodes: int = 0) -> list[dict[str, Any]]:
    """One row per (K, W), sorted by W then K. Every run is cut to a common env-step span: from the latest
    first eval point to `budget` (default: the earliest last eval point of all runs). Row keys:
    SCALAR_COLUMNS plus `seeds` and `per_seed` (each seed's figures). Standard-form nAUC ratio vs K=1 at the
    same W with its bootstrap CI (1.0 without CI on K=1 rows; None where there is no K=1 row or its mean
    nAUC is 0); the paper-form ratio is one number per (K, W), no CI. `success_at`: also report success at
    the last eval point at or before that many env steps.

    Runs with per-direction eval curves (all or none, the same names) add `directions` and DIRECTION_COLUMNS
    per name. `train_threshold` (every run then needs its training curve; `TRAIN_CRITERIA` has the task's)
    adds TRAIN_COLUMNS: env steps to that running training success (`train_steps_to_threshold`, up to the
    span's end, at rows with >= `train_min_episodes` episodes), mean +- SEM over the seeds that reached it."""
    curves = [as_curve(r) for r in runs]
    if not curves:
        raise ValueError("summarize: no runs; allowed: a non-empty list of runs")
    seen: set[tuple[int, float, int]] = set()
    for c in curves:
        if (c.K, _key(c.width), c.seed) in seen:
            raise ValueError(f"summarize: {c.label} appears twice; allowed: each (K, width, seed) once")
        seen.add((c.K, _key(c.width), c.seed))
        if c.directions != curves[0].directions:
            raise ValueError(f"summarize: {c.label} has directions {list(c.directions)} but {curves[0].label} "
                             f"{list(curves[0].directions)}; allowed: the same per-direction eval curves in every run")
        if train_threshold is not None and not c.has_train_curve:
            raise ValueError(f"summarize: {c.label} has no training-success curve; allowed: train_threshold=None, "
                             "or runs with train_env_steps, train_success and train_episodes")
    if train_threshold is not None and not (math.isfinite(train_threshold) and 0 < train_threshold <= 1):
        raise ValueError(f"train_threshold={train_threshold!r} is invalid; allowed: 0 < train_threshold <= 1, or None")
    start = max(float(c.env_steps[0]) for c in curves)
    end = min(float(c.env_steps[-1]) for c in curves)
    if budget is not None:
        if not (math.isfinite(budget) and start < budget <= end):
            raise ValueError(f"budget={budget!r} is invalid; allowed: {start:g} < budget <= {end:g} "
                             "(the span every run covers)")
        end = float(budget)
    if not end > start:
        raise ValueError(f"summarize: the runs share no env-step span (latest start {start:g}, earliest end {end:g});"
                         " allowed: runs evaluated over a common span")
    if success_at is not None and not (math.isfinite(success_at) and start <= success_at <= end):
        raise ValueError(f"success_at={success_at!r} is invalid; allowed: {start:g} <= success_at <= {end:g}")
    train = None if train_threshold is None else TrainCriterion(float(train_threshold), train_min_episodes)
    groups: dict[tuple[int, float], list[RunCurve]] = {}
    for c in curves:
        groups.setdefault((c.K, _key(c.width)), []).append(c)
    rows = {key: _row(sorted(g, key=lambda c: c.seed), threshold, reset_s, start, end, success_at, train)
            for key, g in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0]))}
    for (_, w), row in rows.items():
        row["ci_level"] = level
        _add_ratios(row, rows.get((1, w)), n_boot, level, bootstrap_seed)
    return list(rows.values())


def _row(group: list[RunCurve], threshold: float, reset_s: float, start: float, end: float,
         success_at: float | None, train: TrainCriterion | None) -> dict[str, Any]:
    per_seed, cut = [], []
    dirs = group[0].directions
    for full in group:
        c = _truncate(full, start, end)
        if c.env_steps.size < 2:
            raise ValueError(f"{c.label} has {c.env_steps.size} eval point(s) in [{start:g}, {end:g}]; "
                             "allowed: >= 2")
        cut.append(c)
        at = c.env_steps <= success_at if success_at is not None else None
        rec = {
            "seed": c.seed,
            "steps_to_threshold": steps_to_threshold(c.env_steps, c.success, threshold),
            "robot_minutes_to_threshold": robot_minutes_to_threshold(c, threshold, reset_s),
            "wallclock_to_threshold_s": wallclock_to_threshold(c, threshold),
            "nauc_standard": nauc_standard(full.env_steps, full.success, start, end),
            "nauc_paper": _nauc_paper_or_none(c.learner_steps, c.success),
            "final_success": float(c.success[-1]),
            **({"success_at": float(c.success[at][-1])} if at is not None else {}),
        }
        for d in dirs:
            rec[f"final_success_{d}"] = float(c.direction_success[d][-1])
            if at is not None:
                rec[f"success_at_{d}"] = float(c.direction_success[d][at][-1])
        if train is not None:
            i = _train_crossing(full, train.threshold, train.min_episodes, end)
            rec["train_steps_to_threshold"] = None if i is None else float(full.train_env_steps[i])
            rec["train_episodes_at_threshold"] = None if i is None else float(full.train_episodes[i])
        per_seed.append(rec)
    steps = mean_sem(p["steps_to_threshold"] for p in per_seed)
    minutes = mean_sem(p["robot_minutes_to_threshold"] for p in per_seed)
    wall = mean_sem(p["wallclock_to_threshold_s"] for p in per_seed)
    nauc = mean_sem(p["nauc_standard"] for p in per_seed)
    final = mean_sem(p["final_success"] for p in per_seed)
    at = mean_sem(p["success_at"] for p in per_seed) if success_at is not None else (None, None)
    mx, my = seed_mean_curve([c.learner_steps for c in cut], [c.success for c in cut])
    row = {
        "K": group[0].K, "width": group[0].width, "n_seeds": len(group), "threshold": threshold, "reset_s": reset_s,
        "span_start": start, "span_end": end,
        "steps_to_threshold_mean": steps[0], "steps_to_threshold_sem": steps[1],
        "n_reached": sum(p["steps_to_threshold"] is not None for p in per_seed),
        "robot_minutes_to_threshold_mean": minutes[0], "robot_minutes_to_threshold_sem": minutes[1],
        "wallclock_to_threshold_s_mean": wall[0], "wallclock_to_threshold_s_sem": wall[1],
        "nauc_standard_mean": nauc[0], "nauc_standard_sem": nauc[1],
        "nauc_ratio": None, "nauc_ratio_lo": None, "nauc_ratio_hi": None,
        "nauc_paper": _nauc_paper_or_none(mx, my), "nauc_paper_ratio": None,
        "final_success_mean": final[0], "final_success_sem": final[1],
        "success_at_env_steps": success_at, "success_at_mean": at[0], "success_at_sem": at[1],
    }
    if dirs:
        row["directions"] = list(dirs)
    for d in dirs:
        fm, fs = mean_sem(p[f"final_success_{d}"] for p in per_seed)
        row.update({f"final_success_{d}_mean": fm, f"final_success_{d}_sem": fs})
        if success_at is not None:
            am, asem = mean_sem(p[f"success_at_{d}"] for p in per_seed)
            row.update({f"success_at_{d}_mean": am, f"success_at_{d}_sem": asem})
    if train is not None:
        tm, ts = mean_sem(p["train_steps_to_threshold"] for p in per_seed)
        row.update(train_threshold=train.threshold, train_min_episodes=train.min_episodes,
                   train_steps_to_threshold_mean=tm, train_steps_to_threshold_sem=ts,
                   train_n_reached=sum(p["train_steps_to_threshold"] is not None for p in per_seed))
    row.update(seeds=[c.seed for c in group], per_seed=per_seed)
    return row


def _nauc_paper_or_none(x: ArrayLike, y: ArrayLike) -> float | None:
    """The paper form, None for a curve that ends before any learner step (the form has no normaliser)."""
    return nauc_paper(x, y) if np.asarray(x, np.float64)[-1] > 0 else None


def _add_ratios(row: dict[str, Any], base: dict[str, Any] | None, n_boot: int, level: float, seed: int) -> None:
    if base is None:
        return
    if row is base:
        row.update(nauc_ratio=1.0, nauc_paper_ratio=1.0)
        return
    if base["nauc_standard_mean"] > 0:
        r, lo, hi = bootstrap_ratio_ci([p["nauc_standard"] for p in row["per_seed"]],
                                       [p["nauc_standard"] for p in base["per_seed"]], n_boot, level, seed)
        row.update(nauc_ratio=r, nauc_ratio_lo=lo, nauc_ratio_hi=hi)
    if base["nauc_paper"] and row["nauc_paper"] is not None:
        row["nauc_paper_ratio"] = row["nauc_paper"] / base["nauc_paper"]


def find_row(rows: Sequence[Mapping[str, Any]], K: int, width: float) -> Mapping[str, Any] | None:
    """The row of (K, width), or None."""
    return next((r for r in rows if r["K"] == K and _key(r["width"]) == _key(width)), None)


# ---------------------------------------------------------------------------------------------------------
# The paper's numbers (real FR3; ../shared/spec/SYMMGRID_METHOD.md, "Paper results")


@dataclasses.dataclass(frozen=True)
class PaperResult:
    """One task's SERL vs SymmGrid figures as the paper reports them."""

    task: str
    K: int
    width: float
    nauc_ratio: float  # computed by the authors' script: the paper form
    threshold: float | None = None  # eval success the times refer to
    serl_minutes: float | None = None
    symmgrid_minutes: float | None = None
    success_at_env_steps: float | None = None  # the env steps the success figures are at (the runs' end)
    direction_success: tuple[tuple[str, float, float], ...] = ()  # (policy, SERL, SymmGrid) eval success
    train_threshold: float | None = None  # running training success (last 50 episodes) the steps refer to
    serl_train_steps: float | None = None
    symmgrid_train_steps: float | None = None
    serl_nauc: float | None = None  # each method's own nAUC (the authors' script: the paper form)
    symmgrid_nauc: float | None = None
    note: str = ""

    @property
    def speedup(self) -> float | None:
        """SERL's time to the threshold / SymmGrid's."""
        if self.serl_minutes is None or self.symmgrid_minutes is None:
            return None
        return self.serl_minutes / self.symmgrid_minutes


PAPER_PEG = PaperResult("peg_insert", K=27, width=0.30, nauc_ratio=1.22, threshold=0.90, serl_minutes=20.13,
                        symmgrid_minutes=15.9, note="training 100% at 18.5 min avg vs 26")
PAPER_CABLE = PaperResult("cable_route", K=27, width=0.30, nauc_ratio=1.09, threshold=0.932, serl_minutes=18.5,
                          symmgrid_minutes=17.0)
# Relocation, 3 seeds each, SERL = K 1 vs SymmGrid K 3, W 0.175: forward/backward eval success at 10k env steps,
# env steps to 60% training success, each method's nAUC (0.494 / 0.191 = 2.59, the ratio the spec lists).
PAPER_RELOCATION = PaperResult("object_relocation", K=3, width=0.175, nauc_ratio=2.59, success_at_env_steps=10_000,
                               direction_success=(("forward", 0.747, 0.993), ("backward", 0.793, 0.953)),
                               train_threshold=0.6, serl_train_steps=10_000, symmgrid_train_steps=5_851,
                               serl_nauc=0.191, symmgrid_nauc=0.494, note="3 seeds; reset-free, forward and backward")
PAPER = {p.task: p for p in (PAPER_PEG, PAPER_CABLE, PAPER_RELOCATION)}


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def paper_comparison(rows: Sequence[Mapping[str, Any]], task: str) -> list[dict[str, Any]]:
    """Side by side: the paper's SERL and SymmGrid figures against our K=1 and K=paper's K rows at the
    paper's W, each with its ratio (time and steps: SERL / SymmGrid; success and nAUC: SymmGrid / SERL). Our
    times are robot-equivalent minutes, our steps env steps (means over the seeds that reached the threshold,
    `ours_note`); our per-direction success is the final eval (at the rows' span end, `ours_note`)."""
    if task not in PAPER:
        raise ValueError(f"task={task!r} has no paper figures; allowed: {', '.join(sorted(PAPER))}")
    p = PAPER[task]
    base, ours = find_row(rows, 1, p.width), find_row(rows, p.K, p.width)
    if base is None or ours is None:
        have = ", ".join(f"K={r['K']} W={r['width']:g}" for r in rows) or "none"
        raise ValueError(f"paper_comparison({task!r}) needs rows K=1 and K={p.K} at W={p.width:g}; "
                         f"allowed: rows that include both (have: {have})")
    out: list[dict[str, Any]] = []

    def add(quantity: str, ps: float | None, pk: float | None, pr: float | None, o1: Any, ok: Any, orat: Any,
            note: str = "") -> None:
        out.append({"quantity": quantity, "paper_serl": ps, "paper_symmgrid": pk, "paper_ratio": pr,
                    "ours_K1": o1, f"ours_K{p.K}": ok, "ours_ratio": orat, "ours_note": note})

    def reached(n: str) -> str:
        return f"reached {base[n]}/{base['n_seeds']} (K=1), {ours[n]}/{ours['n_seeds']} (K={p.K})"

    if p.threshold is not None:
        for r in (base, ours):
            if not math.isclose(r["threshold"], p.threshold):
                raise ValueError(f"rows were summarised at threshold {r['threshold']:g}; the paper's {task} time is at "
                                 f"{p.threshold:g}; allowed: summarize(runs, threshold={p.threshold:g})")
        m1, mk = base["robot_minutes_to_threshold_mean"], ours["robot_minutes_to_threshold_mean"]
        add(f"minutes to eval {100 * p.threshold:g}% (SERL/SymmGrid)", p.serl_minutes, p.symmgrid_minutes,
            p.speedup, m1, mk, _ratio(m1, mk), "robot-equivalent; " + reached("n_reached"))
        s1, sk = base["steps_to_threshold_mean"], ours["steps_to_threshold_mean"]
        add(f"env steps to eval {100 * p.threshold:g}% (SERL/SymmGrid)", None, None, None, s1, sk, _ratio(s1, sk))
    for d, ps, pk in p.direction_success:
        key = f"final_success_{d}_mean"
        if key not in base or key not in ours:
            raise ValueError(f"rows lack {key}; allowed: rows of runs with per-direction eval curves "
                             f"(metrics with eval_success_{d})")
        a1, ak = base[key], ours[key]
        add(f"{d} eval success at {p.success_at_env_steps:g} env steps (SymmGrid/SERL)", ps, pk, _ratio(pk, ps),
            a1, ak, _ratio(ak, a1), f"ours: the final eval, at {base['span_end']:g} env steps; mean over seeds")
    if p.train_threshold is not None:
        for r in (base, ours):
            if r.get("train_threshold") is None or not math.isclose(r["train_threshold"], p.train_threshold):
                raise ValueError(f"rows lack env steps to {100 * p.train_threshold:g}% training success; allowed: "
                                 f"summarize(runs, train_threshold={p.train_threshold:g}) on runs with training curves")
        t1, tk = base["train_steps_to_threshold_mean"], ours["train_steps_to_threshold_mean"]
        add(f"env steps to {100 * p.train_threshold:g}% training success (SERL/SymmGrid)", p.serl_train_steps,
            p.symmgrid_train_steps, _ratio(p.serl_train_steps, p.symmgrid_train_steps), t1, tk, _ratio(t1, tk),
            "running mean of the last 50 training episodes; " + reached("train_n_reached"))
    add("nAUC ratio, paper form (the paper's figure)", p.serl_nauc, p.symmgrid_nauc, p.nauc_ratio,
        base["nauc_paper"], ours["nauc_paper"], ours["nauc_paper_ratio"],
        "trapezoid of the seed mean over learner steps / (x_end max y)" + _of_directions(ours))
    ci = ("" if ours["nauc_ratio_lo"] is None else
          f"{100 * ours['ci_level']:g}% bootstrap CI [{ours['nauc_ratio_lo']:.3f}, {ours['nauc_ratio_hi']:.3f}]")
    add("nAUC ratio, standard form", None, None, None, base["nauc_standard_mean"], ours["nauc_standard_mean"],
        ours["nauc_ratio"], ci + _of_directions(ours))
    return out


def _of_directions(row: Mapping[str, Any]) -> str:
    dirs = row.get("directions")
    return f"; of the eval success averaged over {' and '.join(dirs)}" if dirs else ""


# ---------------------------------------------------------------------------------------------------------
# Tables


def jsonable(v: Any) -> Any:
    """`v` with NumPy scalars as Python numbers, NaN as None and +-inf as "inf"/"-inf" (strict JSON)."""
    if isinstance(v, Mapping):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_table(rows: Sequence[Mapping[str, Any]], path_csv: str | Path, path_json: str | Path,
                meta: Mapping[str, Any] | None = None) -> tuple[Path, Path]:
    """The rows as CSV (the scalar columns; None as empty) and JSON ({"meta", "rows"}: everything, inf as
    "inf"), each written atomically."""
    if not rows:
        raise ValueError("write_table: no rows; allowed: a non-empty list of summary rows")
    cols = scalar_columns(rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    doc = json.dumps({"meta": jsonable(dict(meta or {})), "rows": jsonable(list(rows))}, indent=1, allow_nan=False)

    def text(s: str):
        return lambda tmp: Path(tmp).write_text(s)

    return fileio.atomic_write(path_csv, text(buf.getvalue())), fileio.atomic_write(path_json, text(doc + "\n"))


def _pm(mean: float | None, sem: float | None, fmt: str) -> str:
    return "-" if mean is None else f"{mean:{fmt}} ± {sem:{fmt}}"


def _num(v: float | None, fmt: str = ".3f") -> str:
    return "-" if v is None else f"{v:{fmt}}"


def _fig(v: float | None) -> str:
    """A figure of the comparison: 4 significant digits, whole numbers from 1,000 up (10000, not 1e+04)."""
    return "-" if v is None else f"{v:.0f}" if abs(v) >= 1000 else f"{v:.4g}"


def _md(header: Sequence[str], body: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in body])


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The summary rows as a markdown table (means ± SEM over seeds); per-direction final success and steps
    to the training-success threshold as extra columns where the rows have them."""
    if not rows:
        raise ValueError("format_table: no rows; allowed: a non-empty list of summary rows")
    pct = f"{100 * rows[0]['threshold']:g}%"
    ci = f"{100 * rows[0].get('ci_level', 0.95):g}%"
    dirs = list(dict.fromkeys(d for r in rows for d in r.get("directions", ())))
    train = next((r["train_threshold"] for r in rows if r.get("train_threshold") is not None), None)
    header = ["K", "W (m)", "seeds", f"env steps to {pct} (reached)", f"robot min to {pct}",
              f"wall-clock s to {pct}", "nAUC", f"nAUC ratio vs K=1 [{ci} CI]", "nAUC, paper form", "ratio, paper form",
              "final success" + (f" ({' and '.join(dirs)} mean)" if dirs else "")]
    header += [f"final {d} success" for d in dirs]
    header += [] if train is None else [f"env steps to {100 * train:g}% training success (reached)"]
    body = []
    for r in rows:
        ratio = _num(r["nauc_ratio"])
        if r["nauc_ratio_lo"] is not None:
            ratio += f" [{r['nauc_ratio_lo']:.3f}, {r['nauc_ratio_hi']:.3f}]"
        cells = [str(r["K"]), f"{r['width']:g}", str(r["n_seeds"]),
                 f"{_pm(r['steps_to_threshold_mean'], r['steps_to_threshold_sem'], '.0f')} "
                 f"({r['n_reached']}/{r['n_seeds']})",
                 _pm(r["robot_minutes_to_threshold_mean"], r["robot_minutes_to_threshold_sem"], ".1f"),
                 _pm(r.get("wallclock_to_threshold_s_mean"), r.get("wallclock_to_threshold_s_sem"), ".0f"),
                 _pm(r["nauc_standard_mean"], r["nauc_standard_sem"], ".3f"), ratio, _num(r["nauc_paper"]),
                 _num(r["nauc_paper_ratio"]), _pm(r["final_success_mean"], r["final_success_sem"], ".2f")]
        cells += [_pm(r.get(f"final_success_{d}_mean"), r.get(f"final_success_{d}_sem"), ".2f") for d in dirs]
        if train is not None:
            cells.append("-" if r.get("train_threshold") is None else
                         f"{_pm(r['train_steps_to_threshold_mean'], r['train_steps_to_threshold_sem'], '.0f')} "
                         f"({r['train_n_reached']}/{r['n_seeds']})")
        body.append(cells)
    return _md(header, body)


def format_comparison(rows: Sequence[Mapping[str, Any]]) -> str:
    """`paper_comparison`'s rows as a markdown table."""
    if not rows:
        raise ValueError("format_comparison: no rows; allowed: paper_comparison's rows")
    k_col = next(k for k in rows[0] if k.startswith("ours_K") and k != "ours_K1")
    header = ["quantity", "paper SERL", "paper SymmGrid", "paper ratio", "ours K=1", f"ours K={k_col[6:]}",
              "ours ratio", "note"]
    return _md(header, ([r["quantity"], _fig(r["paper_serl"]), _fig(r["paper_symmgrid"]),
                         _num(r["paper_ratio"]), _fig(r["ours_K1"]), _fig(r[k_col]),
                         _num(r["ours_ratio"]), r["ours_note"]] for r in rows))
