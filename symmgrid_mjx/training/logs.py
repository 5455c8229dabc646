"""What a run writes as it goes, on the host: metrics files, TensorBoard events, plots and media.

`RunLogger` is the `progress_fn` that `training.runner.run` calls with each `Progress` event: it appends
one JSONL row per seed (in the file as soon as it is written), rewrites `metrics.csv` atomically at each
evaluation, writes TensorBoard event files under `tb/seed_<s>/`, redraws `learning_curve.png`, writes
`eval.gif`, drives the progress bar and prints one line per evaluation. Nothing here is jitted.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np


@dataclasses.dataclass
class Progress:
    """One event of a run: `kind` is "startup", "train" (after a jitted call) or "eval"; `rows` holds one
    metrics dict per seed; `frames` (eval only) maps a camera to (T, H, W, 3) frames of seed 0, world 0."""

    kind: str
    env_steps: int
    rows: list[dict[str, Any]]
    frames: dict[str, np.ndarray] | None = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


ProgressFn = Callable[[Progress], None]


class MetricsLog:
    """JSONL (one os.write per line, O_APPEND: a killed run keeps every row) + a CSV copy rewritten
    atomically by `flush` (fsync'd). A torn last line (a kill mid-write) is dropped when reopened."""

    def __init__(self, run_dir: Path) -> None:
        self.jsonl = run_dir / "metrics.jsonl"
        self.csv = run_dir / "metrics.csv"
        self.rows: list[dict[str, Any]] = []
        if self.jsonl.exists():
            raw = self.jsonl.read_bytes()
            keep = raw[: raw.rfind(b"\n") + 1] if not raw.endswith(b"\n") else raw
            if keep != raw:
                self.jsonl.write_bytes(keep)
            self.rows = [json.loads(line) for line in keep.decode().splitlines() if line.strip()]
        self.fd = os.open(self.jsonl, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def write(self, row: dict[str, Any]) -> None:
        row = {k: (float(v) if isinstance(v, np.floating | float) else v) for k, v in row.items()}
        os.write(self.fd, (json.dumps(row) + "\n").encode())
        self.rows.append(row)

    def flush(self) -> None:
        os.fsync(self.fd)
        keys = sorted({k for r in self.rows for k in r})
        tmp = self.csv.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.csv)

    def close(self) -> None:
        self.flush()
        os.close(self.fd)


class TensorBoardLog:
    """Scalar rows as TensorBoard events, one writer per seed (`tb/seed_<s>/`), x axis env steps."""

    def __init__(self, run_dir: Path) -> None:
        from tensorboardX import SummaryWriter

        self._make = lambda sd: SummaryWriter(str(run_dir / "tb" / f"seed_{sd}"), flush_secs=30)
        self.writers: dict[int, Any] = {}

    def write(self, row: dict[str, Any]) -> None:
        sd = int(row.get("seed", 0))
        if sd not in self.writers:
            self.writers[sd] = self._make(sd)
        w = self.writers[sd]
        for k, v in row.items():
            if k not in ("seed", "env_steps") and isinstance(v, int | float) and np.isfinite(v):
                w.add_scalar(k, float(v), int(row["env_steps"]))

    def flush(self) -> None:
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        for w in self.writers.values():
            w.close()


def plot_curves(run_dir: Path, rows: Sequence[dict[str, Any]], peaks: Sequence[str] = (),
                goal_angle: bool = True) -> None:
    """`learning_curve.png`: success against env steps and wall-clock (each direction too, where the run has
    two policies, and the share of eval episodes that reached each of the task's `peaks`), final goal distance
    and, where the task's success has an orientation condition (`goal_angle`), angle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4 if goal_angle else 3, figsize=(18 if goal_angle else 13.5, 3.6))
    seeds = sorted({r.get("seed", 0) for r in rows})
    panels = [(axes[2], "eval_goal_distance", 100.0, "final goal distance (cm)")]
    if goal_angle:
        panels.append((axes[3], "eval_goal_angle", 180.0 / np.pi, "final goal angle (deg)"))
    for ax, key, scale, ylabel in panels:
        for i, sd in enumerate(seeds):
            ev = [r for r in rows if key in r and r.get("seed", 0) == sd]
            ax.plot([r["env_steps"] for r in ev], [scale * r[key] for r in ev], "o-", color=f"C{i % 10}",
                    label=f"eval s{sd}")
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    for ax, xkey, xlabel in ((axes[0], "env_steps", "env steps"), (axes[1], "wall_s", "wall-clock (s)")):
        for i, sd in enumerate(seeds):
            ev = [r for r in rows if "eval_success" in r and r.get("seed", 0) == sd]
            tr = [r for r in rows if "train_success" in r and r.get("seed", 0) == sd]
            c = f"C{i % 10}"
            if tr:
                ax.plot([r[xkey] for r in tr], [r["train_success"] for r in tr], color=c, alpha=0.35,
                        label=f"train s{sd} (running 50)")
            if ev:
                ax.plot([r[xkey] for r in ev], [r["eval_success"] for r in ev], "o-", color=c, label=f"eval s{sd}")
                for way, style in (("forward", "^--"), ("backward", "v:")):  # a reset-free task's two policies
                    if f"eval_success_{way}" in ev[0]:
                        ax.plot([r[xkey] for r in ev], [r[f"eval_success_{way}"] for r in ev], style, color=c,
                                alpha=0.7, ms=4, label=f"eval {way} s{sd}")
                for name in peaks:
                    ax.plot([r[xkey] for r in ev], [r.get(f"eval_{name}", np.nan) for r in ev], "s-.", color=c,
                            alpha=0.5, ms=3, label=f"eval {name} s{sd}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=7)
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    tmp = run_dir / ".learning_curve.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, run_dir / "learning_curve.png")


def write_eval_gif(run_dir: Path, frames: dict[str, np.ndarray], cameras: Sequence[str]) -> None:
    """`eval.gif` of seed 0, world 0 (both cameras side by side), up to the end of its episode."""
    if not frames or not cameras:
        return
    from symmgrid_mjx.render import media

    arr = {c: np.asarray(frames[c]) for c in cameras}
    lit = np.flatnonzero(np.any([arr[c].reshape(len(arr[c]), -1).any(1) for c in cameras], 0))
    n = int(lit[-1]) + 1 if lit.size else 0  # frames after world 0's episode ended are zeros
    clip = [media.tile([{c: arr[c][t] for c in cameras}], list(cameras)) for t in range(n)]
    media.write_gif(run_dir / "eval.gif", clip, fps=10)


class RunLogger:
    """The CLI's `progress_fn`: metrics files, TensorBoard, plots, the eval GIF, a progress bar and one printed
    line per evaluation. `close()` flushes everything (call it in a `finally`)."""

    def __init__(self, run_dir: str | Path, total_steps: int, cameras: Sequence[str] = (), progress: bool = True,
                 log: Callable[[str], None] = print, tensorboard: bool = True, peaks: Sequence[str] = (),
                 goal_angle: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.peaks = tuple(peaks)  # the task's `PEAK_METRICS`
        self.goal_angle = goal_angle  # the task's `GOAL_ANGLE`
        self.total_steps, self.cameras, self.progress, self.log = total_steps, tuple(cameras), progress, log
        self.tensorboard = tensorboard
        self.metrics: MetricsLog | None = None  # opened at the first event: a run whose setup fails writes nothing
        self.tb: TensorBoardLog | None = None
        self.bar: Any = None
        self._steps = 0

    def _open(self) -> None:
        from tqdm.auto import tqdm

        self.metrics = MetricsLog(self.run_dir)
        self.tb = TensorBoardLog(self.run_dir) if self.tensorboard else None
        self._steps = max((r["env_steps"] for r in self.metrics.rows), default=0)
        self.bar = tqdm(total=self.total_steps, initial=self._steps, disable=not self.progress, desc="env steps",
                        unit="step")

    def __call__(self, p: Progress) -> None:
        if p.kind == "startup":
            self.log("startup: " + ", ".join(f"{k} {v:.1f}" for k, v in p.info.items()))
            return
        if self.metrics is None:
            self._open()
        for row in p.rows:
            self.metrics.write(row)
            if self.tb is not None:
                self.tb.write(row)
        if p.kind == "train":
            self.bar.update(max(p.env_steps - self._steps, 0))
            self._steps = p.env_steps
            return
        self.metrics.flush()
        if self.tb is not None:
            self.tb.flush()
        plot_curves(self.run_dir, self.metrics.rows, self.peaks, self.goal_angle)
        if p.frames is not None:
            write_eval_gif(self.run_dir, p.frames, self.cameras)
        sr = np.array([r["eval_success"] for r in p.rows], np.float64)
        cm = [round(100 * r["eval_goal_distance"], 1) for r in p.rows]
        deg = [round(float(np.degrees(r["eval_goal_angle"])), 1) for r in p.rows] if self.goal_angle else None
        self.bar.set_postfix(eval=f"{sr.mean():.2f}")
        ways = [k.removeprefix("eval_success_") for k in p.rows[0] if k.startswith("eval_success_")]
        by_way = "".join(f", {w} {[round(r[f'eval_success_{w}'], 2) for r in p.rows]}" for w in ways)
        by_way += "".join(f", {k} {[round(r[f'eval_{k}'], 2) for r in p.rows]}" for k in self.peaks
                          if f"eval_{k}" in p.rows[0])
        self.log(f"eval @ {p.env_steps} env steps, {p.rows[0]['wall_s']:.0f} s: success {np.round(sr, 2).tolist()}"
                 f"{by_way}, final goal distance {cm} cm{'' if deg is None else f', angle {deg} deg'} "
                 f"({p.rows[0]['eval_episodes']} episodes "
                 "per seed" + (" and direction)" if ways else ")"))

    def close(self) -> None:
        if self.metrics is None:
            return
        self.bar.close()
        self.metrics.close()
        if self.tb is not None:
            self.tb.close()
