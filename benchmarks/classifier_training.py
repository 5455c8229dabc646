"""A classifier-rewarded run against the privileged-reward run: same task, K, W, seeds and schedule.

  python benchmarks/classifier_training.py --classifier runs/clf128/classifier --K 27 --seeds 3 --env-steps 20000
Trains `python -m symmgrid_mjx train` twice into --out-dir (privileged/, classifier/), the second with
`--reward classifier --classifier DIR`; eval success is the privileged success in both. Writes
benchmarks/results/classifier_training_<task>_<device-tag>.json: per reward and seed the eval curve (env steps,
success, wall-clock), env steps and wall-clock to 90%, nAUC (area / span over env steps), final eval success
and the false positives (training steps the classifier called a success that was not one). Arguments after
`--` go to both `train` commands (e.g. `-- --image-size 64`); the classifier must match the image size.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import write_result  # noqa: E402

REWARDS = ("privileged", "classifier")


def per_seed(run_dir: Path, threshold: float) -> list[dict[str, Any]]:
    """Each seed's curve and figures from a run directory's metrics.jsonl."""
    from symmgrid_mjx.study import analysis

    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    out = []
    for sd in sorted({r["seed"] for r in rows}):
        ev = sorted((r for r in rows if r["seed"] == sd and "eval_success" in r), key=lambda r: r["env_steps"])
        tr = [r for r in rows if r["seed"] == sd and "false_positives" in r]
        x = [float(r["env_steps"]) for r in ev]
        y = [float(r["eval_success"]) for r in ev]
        wall = [float(r["wall_s"]) for r in ev]
        steps = analysis.steps_to_threshold(x, y, threshold)
        out.append({"seed": sd, "env_steps": x, "success": y, "wall_s": wall, "steps_to_90": steps,
                    "wallclock_to_90_s": None if steps is None else wall[x.index(steps)],
                    "nauc": analysis.nauc_standard(x, y), "final_eval_success": y[-1],
                    "false_positives": int(tr[-1]["false_positives"]) if tr else 0})
    return out


def finished(run_dir: Path, env_steps: int) -> bool:
    f = run_dir / "metrics.jsonl"
    return f.is_file() and any("eval_success" in r and r["env_steps"] >= env_steps
                               for r in (json.loads(x) for x in f.read_text().splitlines() if x.strip()))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ours, extra = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--classifier", required=True, help="a classifier folder (`classifier train --out`)")
    p.add_argument("--task", default="peg_insert")
    p.add_argument("--K", type=int, default=27)
    p.add_argument("--width", type=float, default=0.3)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--env-steps", type=int, default=20_000)
    p.add_argument("--out-dir", default=None, help="default runs/classifier_training_<task>_K<K>")
    p.add_argument("--device-tag", default=None, help="suffix of the JSON name (default: cpu, h100, h200, ...)")
    a = p.parse_args(ours)
    from learner_throughput import device_tag

    from symmgrid_mjx import cli
    from symmgrid_mjx.study import analysis

    out = Path(a.out_dir or ROOT / "runs" / f"classifier_training_{a.task}_K{a.K}")
    common = ["train", "--task", a.task, "--K", str(a.K), "--width", str(a.width), "--num-seeds", str(a.seeds),
              "--env-steps", str(a.env_steps), *extra]
    runs = {}
    for reward in REWARDS:
        rd = out / reward
        flags = ["--reward", "classifier", "--classifier", a.classifier] if reward == "classifier" else []
        if not finished(rd, a.env_steps):  # a finished run is kept: rerun the same line after a cut
            if rd.exists():
                shutil.rmtree(rd)
            rc = cli.main([*common, *flags, "--run-dir", str(rd)])
            if rc:
                return rc
        runs[reward] = per_seed(rd, 0.9)
    summary = {}
    for reward, seeds in runs.items():
        summary[reward] = {
            "nauc_mean_sem": analysis.mean_sem(s["nauc"] for s in seeds),
            "steps_to_90_mean_sem": analysis.mean_sem(s["steps_to_90"] for s in seeds),
            "wallclock_to_90_s_mean_sem": analysis.mean_sem(s["wallclock_to_90_s"] for s in seeds),
            "final_eval_success_mean_sem": analysis.mean_sem(s["final_eval_success"] for s in seeds),
            "reached_90": sum(s["steps_to_90"] is not None for s in seeds),
            "false_positives": sum(s["false_positives"] for s in seeds)}
    tag = a.device_tag or device_tag()
    path = ROOT / "benchmarks" / "results" / f"classifier_training_{a.task}_{tag}.json"
    clf = json.loads((Path(a.classifier) / "classifier.json").read_text())
    write_result(path, "classifier_training", {
        "task": a.task, "K": a.K, "width": a.width, "seeds": a.seeds, "env_steps": a.env_steps,
        "train_args": common[1:], "classifier": str(a.classifier), "classifier_spec": clf,
        "runs": runs, "summary": summary,
        "notes": "eval success = the privileged success in both runs; false_positives = training env steps "
                 "whose classifier reward was 1 while the privileged success was 0, summed over seeds"})
    for reward, s in summary.items():
        print(f"{reward}: nAUC {s['nauc_mean_sem'][0]:.3f}, reached 90% {s['reached_90']}/{a.seeds}, "
              f"false positives {s['false_positives']}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
