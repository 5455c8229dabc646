"""Running a pre-study: the grid's programs one after another through `training.runner.run`, resumably.

A study directory holds `study.json` (the `StudyConfig`, the training config every program shares and the
accumulated wall-clock), `demos.npz` (collected once, shared by every program), `programs/pNNN/` (one
ordinary run directory per program: config.json, metrics.jsonl, the final checkpoint) and, once a program
has finished, its `done.json` (wall-clock, runs, device, finish time). A killed study resumes with
`--resume DIR`: finished programs are kept, an unfinished one restarts from scratch (each run is seeded, so
it comes out as it would have). Every program reuses the first one's compiled `Trainer` (K, W and seed are
data). When all are done, `results.json`, `results.csv`, `table.md`, `heatmap.png` and `curves.png` are
written from the programs' metrics.
Host-side; the jitted programs are `training.programs`'.
"""

from __future__ import annotations

import datetime
import json
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from symmgrid_mjx.fileio import atomic_write
from symmgrid_mjx.study.grid import REGIMES, StudyConfig
from symmgrid_mjx.training import logs, runner
from symmgrid_mjx.training import programs as programs_mod
from symmgrid_mjx.training.config import TrainConfig, resolve_profile

STUDY_FILE = "study.json"


def train_config(study: StudyConfig, overrides: Mapping[str, Any], platform: str) -> TrainConfig:
    """The training config every program of `study` shares: defaults <- the device profile <- the regime <-
    `overrides` (dotted paths, the user's flags) <- the task and the grid's bounds (symmetry.K = largest K)."""
    fixed = {"env.task": study.task, "symmetry.K": max(study.K), "symmetry.width": max(study.width),
             "run.seed": study.seed}
    clash = sorted(set(overrides) & set(fixed))
    if clash:
        raise ValueError(f"{clash[0]} is invalid in a study; allowed: --task, --K, --width, --seed of the study")
    return resolve_profile({**REGIMES[study.regime], **overrides, **fixed}, platform)


def program_config(base: TrainConfig, study: StudyConfig, study_dir: Path, i: int) -> TrainConfig:
    return base.with_overrides({"run.runs": study.programs()[i], "run.run_dir": str(_program_dir(study_dir, i))})


class GridProgress:
    """The `progress_fn` of every program: its metrics.jsonl (via `training.logs.MetricsLog`) and one progress
    bar over the env steps of the whole grid."""

    def __init__(self, total: int, done: int, log: Callable[[str], None] = print, progress: bool = True) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, initial=done, desc="study env steps", unit="step", disable=not progress)
        self.log = log
        self.metrics: logs.MetricsLog | None = None
        self.runs = 0
        self._steps = 0

    def start(self, run_dir: Path, runs: int) -> None:
        self.run_dir, self.runs, self._steps = run_dir, runs, 0

    def __call__(self, p: logs.Progress) -> None:
        if p.kind == "startup":
            self.log("startup: " + ", ".join(f"{k} {v:.1f}" for k, v in p.info.items()))
            return
        if self.metrics is None:  # opened at the first row: the runner refuses a directory that holds metrics
            self.metrics = logs.MetricsLog(self.run_dir)
        for row in p.rows[: self.runs]:  # padding rows are not written
            self.metrics.write(row)
        if p.kind == "train":
            self.bar.update(max(p.env_steps - self._steps, 0) * self.runs)
            self._steps = p.env_steps
            return
        self.metrics.flush()
        sr = [r["eval_success"] for r in p.rows[: self.runs]]
        self.bar.set_postfix(eval=f"{sum(sr) / len(sr):.2f}")
        self.log(f"{self.run_dir.name} eval @ {p.env_steps} env steps, {p.rows[0]['wall_s']:.0f} s: mean success "
                 f"{sum(sr) / len(sr):.2f} over {len(sr)} runs")

    def finish_program(self) -> None:
        if self.metrics is not None:
            self.metrics.close()
            self.metrics = None

    def close(self) -> None:
        self.finish_program()
        self.bar.close()


def _write_json(path: Path, obj: Any) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=2, sort_keys=True)))


def load_study(study_dir: str | Path, flag: str = "--resume") -> tuple[StudyConfig, TrainConfig, dict[str, Any]]:
    """The study in `study_dir`; a ValueError naming `flag` (the option that gave the directory) if it holds none."""
    path = Path(study_dir) / STUDY_FILE
    if not path.is_file():
        raise ValueError(f"{flag} {str(study_dir)!r} is invalid; allowed: a study directory (one with {STUDY_FILE})")
    d = json.loads(path.read_text())
    return StudyConfig.from_dict(d["study"]), TrainConfig.from_dict(d["train"]), d


def run_study(study: StudyConfig, base: TrainConfig, study_dir: str | Path, *, resume: bool = False,
              log: Callable[[str], None] = print, progress: bool = True) -> dict[str, Any]:
    """Train every program of `study` (skipping finished ones when resuming) and write the results.

    Under JAX's multi-process runtime (`jax.distributed.initialize`, one process per host; the CLI's
    `--num-processes`), process p of P trains programs p, p + P, ... on its local devices, all in the one
    study directory (a file system every host sees); once every process is done (a barrier over all
    devices), process 0 writes the results. Each run is seeded, so the split does not change them."""
    import jax

    from symmgrid_mjx.study import report

    pid, nproc = jax.process_index(), jax.process_count()
    study_dir = Path(study_dir)
    state_path = study_dir / STUDY_FILE
    if not resume and state_path.exists():
        raise ValueError(f"--study-dir {str(study_dir)!r} is invalid: it already holds a study; allowed: a new "
                         f"directory, or --resume {str(study_dir)!r} to continue it")
    if nproc > 1:  # every process has checked the directory before process 0 writes to it
        _barrier("symmgrid_mjx_study_checked", 600)
    study_dir.mkdir(parents=True, exist_ok=True)
    state = json.loads(state_path.read_text()) if resume else {
        "study": study.to_dict(), "train": base.to_dict(), "wall_s": 0.0, "programs": {}}
    if pid == 0:
        _write_json(state_path, state)
    programs = study.programs()
    mine = [i for i in range(len(programs)) if i % nproc == pid]
    steps_per_run = base.max_transitions()
    total = sum(study.real_runs(i) for i in mine)
    done_runs = sum(study.real_runs(i) for i in mine if _done(study_dir, i))
    bar = GridProgress(total * steps_per_run, done_runs * steps_per_run, log, progress)
    trainer = None
    t0, wall0 = time.perf_counter(), float(state["wall_s"])
    where = f" (process {pid} of {nproc}: programs {mine})" if nproc > 1 else ""
    log(f"study: {len(study.runs())} runs ({len(study.K)} K x {len(study.width)} W x {study.seeds} seeds) in "
        f"{len(programs)} program(s) of {len(programs[0])}, regime {study.regime}, {base.run.env_steps} env steps "
        f"each; {study_dir}{where}")
    try:
        for i in mine:
            if _done(study_dir, i):
                continue
            pdir = _program_dir(study_dir, i)
            if pdir.exists():  # unfinished: restart it
                shutil.rmtree(pdir)
            pdir.mkdir(parents=True)
            if (study_dir / "demos.npz").is_file():
                shutil.copyfile(study_dir / "demos.npz", pdir / "demos.npz")
            cfg = program_config(base, study, study_dir, i)
            bar.start(pdir, study.real_runs(i))
            tp = time.perf_counter()
            if trainer is None:  # one compile for every program
                trainer = programs_mod.Trainer(programs_mod.make_setup(cfg))
            summary = runner.run(cfg, progress_fn=bar, trainer=trainer)
            bar.finish_program()
            if not (study_dir / "demos.npz").is_file() and (pdir / "demos.npz").is_file():
                atomic_write(study_dir / "demos.npz", lambda tmp, src=pdir / "demos.npz": shutil.copyfile(src, tmp))
            _write_json(pdir / "done.json", {"wall_s": time.perf_counter() - tp, "runs": programs[i],
                                             "real_runs": study.real_runs(i), "process": pid,
                                             "device": _device_name(), "finished": _utc_now(),
                                             "trace_counts": dict(trainer.trace_counts),
                                             "startup": summary.get("startup", {})})
            if pid == 0:
                state["wall_s"] = wall0 + time.perf_counter() - t0
                state["programs"][f"p{i:03d}"] = {"wall_s": time.perf_counter() - tp}
                state["trace_counts"] = dict(trainer.trace_counts)  # of this process's one Trainer
                _write_json(state_path, state)
    finally:
        bar.close()
    if nproc > 1:
        _barrier("symmgrid_mjx_study_done", 7 * 24 * 3600)  # the others may still train for hours
        for i in range(len(programs)):  # the other processes' programs, as they recorded them
            if i not in mine and _done(study_dir, i):
                state["programs"][f"p{i:03d}"] = {"wall_s": json.loads((_program_dir(study_dir, i) / "done.json")
                                                                      .read_text())["wall_s"]}
    state["wall_s"] = wall0 + time.perf_counter() - t0
    result = {"study_dir": str(study_dir), "process": pid, "programs": mine}
    if pid == 0:
        _write_json(state_path, state)
        result = report.write_results(study_dir)
    if nproc > 1:
        _barrier("symmgrid_mjx_study_results", 3600)  # every process leaves together
    return result


def _device_name() -> str:
    """The device the program trained on, as the results record it ("NVIDIA H100 80GB HBM3", "cpu (2 cores)")."""
    import os

    import jax

    d = jax.local_devices()[0]
    return d.device_kind if d.platform != "cpu" else f"cpu ({os.cpu_count()} cores)"


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _program_dir(study_dir: Path, i: int) -> Path:
    return study_dir / "programs" / f"p{i:03d}"


def _done(study_dir: Path, i: int) -> bool:
    return (_program_dir(study_dir, i) / "done.json").is_file()


def _barrier(name: str, timeout_s: int) -> None:
    """Wait for every JAX process (the distributed runtime's coordination service; no device collective)."""
    from orbax.checkpoint import multihost

    multihost.get_barrier_sync_fn()(key=name, timeout_ms=timeout_s * 1000)
