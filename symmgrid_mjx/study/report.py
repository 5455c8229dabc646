"""A finished study's results, from its programs' metrics: table, JSON, CSV, heatmap and curves.

`write_results(study_dir)` reads every program's `metrics.jsonl` (evaluation rows; a reset-free task's
per-direction eval keys and, for a task with a training-success criterion, its train rows), rebuilds each run's
curve, summarises it with `study.analysis` and writes `results.json`, `results.csv`, `table.md`,
`heatmap.png` and `curves.png` atomically into the study directory. Host-side NumPy; nothing is jitted.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from symmgrid_mjx.fileio import atomic_write
from symmgrid_mjx.robot import serl
from symmgrid_mjx.study import analysis, plots
from symmgrid_mjx.study.grid import StudyConfig
from symmgrid_mjx.training.config import TrainConfig


def load_curves(study_dir: str | Path, train_curves: bool = False) -> list[analysis.RunCurve]:
    """Each finished run's evaluation curve (padding rows of the last program dropped), with its policies'
    own eval curves where the rows have them (`eval_success_<direction>`, a reset-free task) and, with
    `train_curves`, its training-success curve (the train rows' env_steps, train_success, episodes)."""
    study_dir = Path(study_dir)
    d = json.loads((study_dir / "study.json").read_text())
    ratio = TrainConfig.from_dict(d["train"]).agent.critic_actor_ratio
    out = []
    for pdir in sorted((study_dir / "programs").glob("p*")):
        done = pdir / "done.json"
        if not done.is_file():
            continue
        meta = json.loads(done.read_text())
        rows = _metrics_rows(pdir)
        for i, (k, w, sd) in enumerate(meta["runs"][: meta["real_runs"]]):
            out.append(_curve([r for r in rows if r.get("run") == i], int(k), float(w), int(sd), ratio, train_curves))
    return out


def train_run_curves(run_dir: str | Path, train_curves: bool = False) -> list[analysis.RunCurve]:
    """A `train` run's evaluation curve per seed (its config's K and W), as `load_curves` gives a study's:
    the README's CPU figure is one."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file() or not (run_dir / "metrics.jsonl").is_file():
        raise ValueError(f"run directory {str(run_dir)!r} is invalid; allowed: a train run's directory (one with "
                         "config.json and metrics.jsonl)")
    cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    rows = _metrics_rows(run_dir)
    seeds = sorted({int(r.get("seed", 0)) for r in rows if "eval_success" in r})
    return [_curve([r for r in rows if int(r.get("seed", 0)) == s], cfg.symmetry.K, cfg.symmetry.width, s,
                   cfg.agent.critic_actor_ratio, train_curves) for s in seeds]


def _metrics_rows(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]


def _curve(rows: list[dict[str, Any]], K: int, width: float, seed: int, ratio: int,
           train_curves: bool) -> analysis.RunCurve:
    """One run's curve from its metrics rows (eval rows; train rows where `train_curves`)."""
    mine = sorted((r for r in rows if "eval_success" in r), key=lambda r: r["env_steps"])
    train = sorted((r for r in rows if "train_success" in r and "eval_success" not in r),
                   key=lambda r: r["env_steps"]) if train_curves else []
    dirs = [x for x in serl.DIRECTIONS if mine and all(f"eval_success_{x}" in r for r in mine)]
    return analysis.RunCurve(
        K=K, width=width, seed=seed,
        env_steps=np.array([r["env_steps"] for r in mine], np.float64),
        learner_steps=np.array([r["updates"] / ratio for r in mine], np.float64),
        success=np.array([r["eval_success"] for r in mine], np.float64),
        episodes=np.array([r["episodes"] for r in mine], np.float64),
        wall_s=np.array([r["wall_s"] for r in mine], np.float64),
        direction_success={x: np.array([r[f"eval_success_{x}"] for r in mine], np.float64) for x in dirs} or None,
        **({} if not train else {
            "train_env_steps": np.array([r["env_steps"] for r in train], np.float64),
            "train_success": np.array([r["train_success"] for r in train], np.float64),
            "train_episodes": np.array([r["episodes"] for r in train], np.float64)}))


def with_baselines(curves: list[analysis.RunCurve], widths: tuple[float, ...]) -> list[analysis.RunCurve]:
    """K = 1 runs (trained once per seed: W changes nothing without copies) listed under every width."""
    out = [c for c in curves if c.K != 1]
    for c in (c for c in curves if c.K == 1):
        out += [dataclasses.replace(c, width=w) for w in widths]
    return out


def _curve_record(c: analysis.RunCurve) -> dict[str, Any]:
    """A run's curve as results.json lists it (per-direction and training curves only where it has them)."""
    out = {"K": c.K, "width": c.width, "seed": c.seed, "env_steps": c.env_steps.tolist(),
           "learner_steps": c.learner_steps.tolist(), "success": c.success.tolist(),
           "episodes": c.episodes.tolist(), "wall_s": c.wall_s.tolist()}
    if c.direction_success is not None:
        out["direction_success"] = {k: v.tolist() for k, v in c.direction_success.items()}
    if c.has_train_curve:
        out.update({k: getattr(c, k).tolist() for k in analysis.TRAIN_FIELDS})
    return out


def write_results(study_dir: str | Path) -> dict[str, Any]:
    """Summarise the study's finished runs into its directory; returns the results dict (also results.json).
    A task with a training-success criterion (`analysis.TRAIN_CRITERIA`: object relocation) also reads the
    training curves and reports the env steps to it."""
    study_dir = Path(study_dir)
    d = json.loads((study_dir / "study.json").read_text())
    study = StudyConfig.from_dict(d["study"])
    cfg = TrainConfig.from_dict(d["train"])
    crit = analysis.TRAIN_CRITERIA.get(study.task)
    curves = load_curves(study_dir, train_curves=crit is not None)
    if crit is not None and not all(c.has_train_curve for c in curves):
        crit = None  # a run without train rows (none trained): no training criterion to report
    train_kw = {} if crit is None else {"train_threshold": crit.threshold, "train_min_episodes": crit.min_episodes}
    runs = with_baselines(curves, study.width)
    rows = analysis.summarize(runs, threshold=study.threshold, **train_kw) if curves else []
    try:  # at the paper's own threshold where it differs from the study's (cable: 93.2%)
        ref = analysis.PAPER.get(study.task)
        at = ref.threshold if ref is not None and ref.threshold is not None else study.threshold
        paper = analysis.paper_comparison(rows if at == study.threshold else analysis.summarize(
            runs, threshold=at, **train_kw), study.task)
    except ValueError as e:  # a grid without the paper's (K, W) or K = 1, or a task the paper did not run
        paper = {"unavailable": str(e)}
    result = {
        "task": study.task, "regime": study.regime, "study": study.to_dict(), "runs": len(curves),
        "runs_planned": len(study.runs()), "env_steps": cfg.run.env_steps, "wallclock_s": float(d["wall_s"]),
        "programs": d.get("programs", {}), "grid": rows, "curves": [_curve_record(c) for c in curves],
        "paper": paper, "train_config": d["train"], "study_dir": str(study_dir),
    }
    analysis.write_table(rows, study_dir / "results.csv", study_dir / "grid.json")
    atomic_write(study_dir / "table.md", lambda tmp: Path(tmp).write_text(analysis.format_table(rows) + "\n"))
    result = analysis.jsonable(result)
    atomic_write(study_dir / "results.json", lambda tmp: Path(tmp).write_text(json.dumps(result, indent=1)))
    if curves:
        plots.heatmap(rows, study_dir / "heatmap.png")
        plots.curves(runs, study_dir / "curves.png", train_threshold=None if crit is None else crit.threshold)
    return result
