"""The reward classifier end to end: `classifier collect`, `train` and `eval` on fresh episodes, recorded.

  python benchmarks/reward_classifier.py --task peg_insert --image-size 32 --per-class 1000 --episodes 1000
Writes benchmarks/results/reward_classifier_<task>_<device-tag>.json: task, device, image size, episodes, the
states evaluated, precision, recall, the confusion matrix (overall and on positives + near misses), the
held-out split's figures, the wall-clock of each stage; the run folder (`--out`) keeps the dataset, the
classifier, eval.json and errors.png (false positives and negatives).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import write_result  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="peg_insert")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--per-class", type=int, default=1000)
    p.add_argument("--collect-worlds", type=int, default=32)
    p.add_argument("--steps", type=int, default=2000, help="classifier training steps")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--episodes", type=int, default=1000, help="fresh episodes evaluated")
    p.add_argument("--eval-worlds", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder (default runs/reward_classifier_<task>_<size>)")
    p.add_argument("--device-tag", default=None, help="suffix of the JSON name (default: cpu, h100, h200, ...)")
    a = p.parse_args(argv)
    from learner_throughput import device_tag

    from symmgrid_mjx import reward as rw
    from symmgrid_mjx.training import classifier as tcl

    out = Path(a.out or ROOT / "runs" / f"reward_classifier_{a.task}_{a.image_size}")
    if (out / "data" / "dataset.json").exists() or (out / "classifier" / "classifier.json").exists():
        raise SystemExit(f"--out {str(out)!r} already holds a run; allowed: a new folder")
    wall = {}
    t0 = time.perf_counter()
    collected = tcl.collect(tcl.CollectConfig(task=a.task, image_size=a.image_size, per_class=a.per_class,
                                              num_worlds=a.collect_worlds, seed=a.seed), out / "data")
    wall["collect_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cfg = tcl.TrainClassifierConfig(steps=a.steps, batch_size=a.batch_size, seed=a.seed)
    held_out = tcl.train(cfg, out / "data", out / "classifier")
    wall["train_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ev = tcl.evaluate(rw.load_classifier(out / "classifier"), episodes=a.episodes, num_worlds=a.eval_worlds,
                      seed=a.seed + 1, out=out / "eval")
    wall["eval_s"] = time.perf_counter() - t0
    tag = a.device_tag or device_tag()
    path = ROOT / "benchmarks" / "results" / f"reward_classifier_{a.task}_{tag}.json"
    write_result(path, "reward_classifier", {
        "task": a.task, "image_size": a.image_size, "cameras": ev["cameras"], "episodes": ev["episodes"],
        "states": ev["states"], "precision": ev["precision"], "recall": ev["recall"], "accuracy": ev["accuracy"],
        "confusion": {k: ev[k] for k in ("tp", "fp", "fn", "tn")}, "near_miss": ev["near_miss"],
        "positive_rate": ev["positive_rate"], "held_out": held_out,
        "dataset": {k: collected[k] for k in ("frames", "positives", "near_misses", "episodes", "frames_seen")},
        "training": dataclasses.asdict(cfg) | {"classifier": cfg.classifier.to_dict()}, "wallclock": wall,
        "targets": {"precision": 0.99, "recall": 0.95},
        "notes": "states of fresh episodes of the collection's policy mixture (scripted expert + per-world action "
                 "noise, termination off), labelled by the privileged success; near_miss: positives and negatives "
                 f"within {tcl.NEAR_MISS_M} m of the goal"})
    print(f"wrote {path}: precision {ev['precision']:.4f}, recall {ev['recall']:.4f} on {ev['states']} states")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
