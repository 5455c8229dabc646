"""`train` runs as a benchmark: per (K, W) the env steps, wall-clock and robot minutes to 90% eval success, nAUC
and final success, mean +- SEM over seeds (`study.analysis`, as the pre-study reports them), with the ratio
against K = 1 where a K = 1 run is given. Reads the runs' config.json and metrics.jsonl; trains nothing.

  python -m symmgrid_mjx train --run-dir runs/cpu_profile_s0        # the README's main command on a CPU
  python benchmarks/train_run.py --run-dir runs/cpu_profile_s0 --device-tag cpu
  python benchmarks/train_run.py --run-dir runs/k1 --run-dir runs/k27 --device-tag h100   # K = 1 against K = 27
Writes benchmarks/results/train_run_<task>_<device-tag>.json and its _curves.png. Run it on the machine the runs
trained on (its `device` is this machine's); `--git-commit` names the commit they trained at (default HEAD).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import write_result  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", action="append", required=True, help="a train run's directory (repeatable)")
    p.add_argument("--threshold", type=float, default=0.9, help="eval success counted as learned (default 0.9)")
    p.add_argument("--device-tag", default=None, help="suffix of the JSON name (default: cpu, h100, h200, ...)")
    p.add_argument("--git-commit", default=None, help="the commit the runs trained at (default: this checkout's)")
    p.add_argument("--out", default=None, help="the JSON path (default results/train_run_<task>_<tag>.json)")
    a = p.parse_args(argv)
    if not 0 < a.threshold <= 1:
        p.error(f"--threshold {a.threshold} is invalid; allowed: 0 < threshold <= 1")
    import json

    from symmgrid_mjx.study import analysis, plots, report
    from symmgrid_mjx.training.config import TrainConfig

    curves, configs, run_wall = [], {}, {}
    try:
        for d in a.run_dir:
            mine = report.train_run_curves(d)
            curves += mine
            configs[d] = json.loads((Path(d) / "config.json").read_text())
            run_wall[d] = max(float(c.wall_s[-1]) for c in mine)  # at its last eval: the run's end
        rows = analysis.summarize(curves, threshold=a.threshold)
    except ValueError as e:
        p.error(str(e))
    tasks = sorted({TrainConfig.from_dict(c).env.task for c in configs.values()})
    if len(tasks) != 1:
        p.error(f"--run-dir: runs of tasks {tasks} are invalid together; allowed: runs of one task")
    from learner_throughput import device_tag

    out = Path(a.out or ROOT / "benchmarks" / "results" / f"train_run_{tasks[0]}_{a.device_tag or device_tag()}.json")
    png = out.with_name(out.stem + "_curves.png")
    plots.curves(curves, png, threshold=a.threshold, title=f"{tasks[0]}: train runs")
    write_result(out, "train_run", {
        **({"git_commit": a.git_commit} if a.git_commit else {}), "task": tasks[0], "run_dirs": a.run_dir,
        "run_wall_s": run_wall, "grid": analysis.jsonable(rows), "curves": [c.to_dict() for c in curves],
        "run_configs": configs, "figures": [png.name],
        "notes": "eval success of the deterministic policy; wall-clock from the run's start (compile included); "
                 "nAUC standard form (area / span per seed over env steps)"})
    print(out, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
