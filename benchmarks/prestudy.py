"""The K x width pre-study as a benchmark: run `python -m symmgrid_mjx study` (or resume it), then record it.

  python benchmarks/prestudy.py --study-dir runs/prestudy_peg -- --K 1,3,9,27 --width 0.1,0.175,0.3 --seeds 5
  python benchmarks/prestudy.py --study-dir runs/prestudy_peg --resume     # a study cut short: go on
  python benchmarks/prestudy.py --study-dir runs/prestudy_peg --report     # or record its finished programs
Writes benchmarks/results/<name>_<device-tag>.json (name: prestudy_<task> unless --name): device, regime,
runs, env_steps, wallclock_s (compile included, summed over resumed sessions), per (K, W) the per-seed nAUC
(both forms), the summary rows and the comparison with the paper; the study directory keeps the curves,
heatmap and table. The JSON's `command` is the line that created the study (the same line with --resume
finishes it), its `device` and `date` those of the machine the programs trained on.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import command, write_result  # noqa: E402

COMMAND_FILE = "benchmark_command.json"  # the argv after `--` that created the study, for a later --resume/--report


def record(study_dir: Path, tag: str, study_argv: list[str], out: Path | None = None, name: str | None = None) -> Path:
    """Write the study's results JSON. `device` and `date` are those of the machine its programs trained on
    (their done.json), not the one recording; `command` is the line that creates the study (resuming it
    with the same line finishes it)."""
    res = json.loads((study_dir / "results.json").read_text())
    grid = [{"K": r["K"], "width": r["width"], "nauc": [p["nauc_standard"] for p in r["per_seed"]],
             "nauc_paper_form": [p["nauc_paper"] for p in r["per_seed"]],
             **{k: v for k, v in r.items() if k != "per_seed"}} for r in res["grid"]]
    out = out or ROOT / "benchmarks" / "results" / f"{name or 'prestudy_' + res['task']}_{tag}.json"
    figures = []
    if (study_dir / "curves.png").is_file():  # the curves with SEM bands, beside the JSON
        fig = out.with_name(out.stem + "_curves.png")
        fig.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(study_dir / "curves.png", fig)
        figures.append(fig.name)
    done = [json.loads(p.read_text()) for p in sorted((study_dir / "programs").glob("p*/done.json"))]
    trained_on = {"device": " + ".join(sorted({d["device"] for d in done if "device" in d})) or None,
                  "date": max((d["finished"][:10] for d in done if "finished" in d), default=None)}
    created = ["--study-dir", str(study_dir), *(["--name", name] if name else []), "--device-tag", tag]
    write_result(out, "prestudy", {
        **{k: v for k, v in trained_on.items() if v}, "recorded_by": command(),
        "command": shlex.join(["python", "benchmarks/prestudy.py", *created, "--", *study_argv]) if study_argv
        else command(),
        "study_command": shlex.join(["python", "-m", "symmgrid_mjx", "study", "--study-dir", str(study_dir),
                                     *study_argv]), "task": res["task"],
        "regime": res["regime"], "runs": res["runs"], "runs_planned": res["runs_planned"],
        "env_steps": res["env_steps"], "wallclock_s": res["wallclock_s"], "programs": res["programs"],
        "grid": grid, "paper": res["paper"], "study": res["study"], "curves": res["curves"],
        "train_config": res["train_config"], "figures": figures,
        "notes": "nauc: the standard form (area / span, per seed, over env steps); nauc_paper_form: the authors' "
                 "script (seed-mean curve over learner steps / (x_end * max y)); K = 1 is trained once per seed "
                 "and is every width's baseline"})
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ours, study_argv = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--study-dir", required=True)
    p.add_argument("--resume", action="store_true", help="continue the study in --study-dir")
    p.add_argument("--report", action="store_true",
                   help="record the finished programs of the study in --study-dir as they are (no training)")
    p.add_argument("--device-tag", default=None, help="suffix of the JSON name (default: cpu, h100, h200, ...)")
    p.add_argument("--name", default=None, help="the JSON's name before the tag (default prestudy_<task>)")
    a = p.parse_args(ours)
    from symmgrid_mjx import cli

    study_dir = Path(a.study_dir)
    if not (a.resume or a.report):  # what created the study, for recording it after a --resume or --report
        study_dir.mkdir(parents=True, exist_ok=True)
        (study_dir / COMMAND_FILE).write_text(json.dumps({"study_argv": study_argv}) + "\n")
    full = (["study", "--report", a.study_dir] if a.report else ["study", "--resume", a.study_dir] if a.resume
            else ["study", "--study-dir", a.study_dir, *study_argv])
    rc = cli.main(full)
    if rc:
        return rc
    from learner_throughput import device_tag

    if (study_dir / COMMAND_FILE).is_file():
        study_argv = json.loads((study_dir / COMMAND_FILE).read_text())["study_argv"]
    print(record(study_dir, a.device_tag or device_tag(), study_argv, name=a.name), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
