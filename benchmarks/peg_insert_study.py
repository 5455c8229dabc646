"""Peg insertion from pixels: SERL baseline (K = 1) against SymmGrid (K = 27, W = 0.3), several seeds.

Each K trains its seeds together (vmapped in one XLA program, one compile), to a fixed env-step
budget, evaluating the deterministic policy every `--eval-every` env steps. Per seed it reports env
steps and wall-clock to 90% eval success (null where not reached; wall-clock includes compile and
is of the joint multi-seed run), the standard nAUC over [0, budget] and the final eval success; and
the nAUC ratio K=27 / K=1 of the seed means. Curves with SEM bands go to a PNG.

    python benchmarks/peg_insert_study.py --seeds 3 --env-steps 60000 --device-tag h100
    python benchmarks/peg_insert_study.py --combine a.json b.json --out c.json   # K values run apart
Writes benchmarks/results/peg_insert_study_<device-tag>.json (atomically) and its _curves.png (named in the
JSON's `figures`, shown by RESULTS.md); each K's run dir (metrics, logs, demos) goes under --runs-dir (runs/).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_commit, header, utc_date  # noqa: E402

from symmgrid_mjx.study import analysis as an  # noqa: E402
from symmgrid_mjx.training.config import TrainConfig  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def _eval_curves(run_dir: Path, metrics_file: bool = False) -> dict[int, dict[str, np.ndarray]]:
    path = run_dir if metrics_file else run_dir / "metrics.jsonl"
    return _curves([json.loads(line) for line in path.read_text().splitlines() if line.strip()])


def _curves(rows: list[dict]) -> dict[int, dict[str, np.ndarray]]:
    """Per seed, the eval rows' env steps, wall-clock and eval success (metrics.jsonl rows or progress rows)."""
    out: dict[int, dict[str, list]] = {}
    for r in rows:
        if "eval_success" in r:
            d = out.setdefault(r.get("seed", 0), {"steps": [], "wall": [], "success": []})
            d["steps"].append(r["env_steps"])
            d["wall"].append(r["wall_s"])
            d["success"].append(r["eval_success"])
            if "eval_s" in r:  # where the wall-clock went (cumulative; first calls include compile)
                d.setdefault("clock", {}).update({k: r[k] for k in ("eval_s", "collect_s", "train_s")})
    return {s: {k: v if k == "clock" else np.asarray(v, float) for k, v in d.items()} for s, d in out.items()}


def main() -> None:
    import jax

    from symmgrid_mjx.training import logs, runner

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--K-values", default="1,27")
    ap.add_argument("--width", type=float, default=0.3)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0, help="first seed (seeds are seed .. seed + seeds - 1)")
    ap.add_argument("--env-steps", type=int, default=60_000)
    ap.add_argument("--eval-every", type=int, default=4096)
    ap.add_argument("--eval-episodes", type=int, default=50)
    ap.add_argument("--num-worlds", type=int, default=64)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--updates-per-iter", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--compute-dtype", default="float32")
    ap.add_argument("--conv-trunk", default=None, help="conv encoder trunk variant (default: the GPU profile's)")
    ap.add_argument("--threshold", type=float, default=0.9)
    ap.add_argument("--task", default="peg_insert")
    ap.add_argument("--runs-dir", default="runs/study", help="each K's run dir goes here (git-ignored runs/)")
    ap.add_argument("--device-tag", default=None)
    ap.add_argument("--combine", nargs="+", default=None, metavar="JSON",
                    help="merge these study JSONs (K entries, or single-seed runs of one K) into --out and re-plot, "
                         "nAUC over [0, --span]; trains nothing")
    ap.add_argument("--span", type=float, default=None,
                    help="with --combine: nAUC span in env steps (default: the shortest merged run's)")
    ap.add_argument("--from-metrics", nargs="+", default=None, metavar="K=METRICS_JSONL",
                    help="build the JSON from runs' metrics.jsonl (nAUC over [0, --env-steps]); trains nothing")
    ap.add_argument("--device-name", default=None, help="with --from-metrics: the device the runs used")
    ap.add_argument("--out", default=None, help="output JSON (default results/<task>_study_<tag>.json)")
    args = ap.parse_args()
    if args.from_metrics:
        from_metrics(args.from_metrics, args, Path(args.out or RESULTS / f"{args.task}_study_{args.device_tag}.json"))
        return
    if args.combine:
        combine(args.combine, Path(args.out or RESULTS / f"{args.task}_study_{args.device_tag or 'combined'}.json"),
                span=args.span)
        return
    tag = args.device_tag or jax.devices()[0].platform
    out = Path(args.out) if args.out else RESULTS / f"{args.task}_study_{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    doc: dict = {**header(f"{args.task}_study"), "settings": vars(args), "K": {}}

    def flush() -> None:
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, out)

    curves: dict[int, dict] = {}
    try:
        k_values = [int(k) for k in args.K_values.split(",")]
    except ValueError:
        ap.error(f"--K-values {args.K_values!r} is invalid; allowed: comma-separated integers such as 1,27")
    configs = {K: _config(ap, {
        "env.task": args.task, "symmetry.K": K, "symmetry.width": args.width, "run.seed": args.seed,
        "run.num_seeds": args.seeds, "run.env_steps": args.env_steps, "run.eval_every": args.eval_every,
        "run.eval_episodes": args.eval_episodes, "run.num_worlds": args.num_worlds,
        "env.image_size": args.image_size, "run.updates_per_iter": args.updates_per_iter,
        "run.batch_size": args.batch_size, "agent.network.compute_dtype": args.compute_dtype,
        **({"agent.network.conv_trunk": args.conv_trunk} if args.conv_trunk else {}),
        "run.run_dir": f"{args.runs_dir}/{args.task}_K{K}", "run.checkpoint_every": 10**9,
    }) for K in k_values}  # all validated before the first K trains
    for K, cfg in configs.items():
        rows: list[dict] = []
        logger = logs.RunLogger(cfg.run.run_dir, cfg.run.env_steps, progress=False, tensorboard=False,
                                log=lambda m, K=K: print(f"[K={K}] {m}", flush=True))

        def progress(p: logs.Progress, logger: logs.RunLogger = logger, rows: list[dict] = rows) -> None:
            logger(p)
            rows.extend(p.rows)

        try:
            summary = runner.run(cfg, progress_fn=progress)
        finally:
            logger.close()
        ev = _curves(rows)
        curves[K] = ev
        doc["K"][str(K)] = {"config": cfg.to_dict(), **_k_entry(ev, args, args.env_steps),
                            "total_wall_s": summary["wall_s"], "startup_s": summary.get("startup")}
        flush()
    _finish(doc, curves, args, out, flush)


def _config(ap: argparse.ArgumentParser, fields: dict) -> TrainConfig:
    """The GPU profile with these fields; a bad value exits 2 with the config's one-line error."""
    from symmgrid_mjx.training.config import resolve_profile

    try:
        return resolve_profile(fields, "gpu")
    except ValueError as e:
        ap.error(str(e))


def _k_entry(ev: dict[int, dict[str, np.ndarray]], args: argparse.Namespace, span: float) -> dict:
    """Per-seed figures (steps/wall-clock to threshold, nAUC over [0, span], final success) and the mean."""
    per_seed = []
    for seed, c in sorted(ev.items()):
        keep = c["steps"] <= span
        per_seed.append({
            "seed": seed,
            "steps_to_90": an.steps_to_threshold(c["steps"][keep], c["success"][keep], args.threshold),
            # the first x reaching the threshold, x = wall-clock here (the same eval point as steps_to_90)
            "wallclock_to_90_s": an.steps_to_threshold(c["wall"][keep], c["success"][keep], args.threshold),
            "nauc": an.nauc_standard(c["steps"], c["success"], 0, span),
            "final_eval_success": float(c["success"][keep][-1]),
            "curve": {"env_steps": c["steps"].tolist(), "wall_s": c["wall"].tolist(),
                      "eval_success": c["success"].tolist()},
            **({"clock_at_last_eval_s": c["clock"]} if "clock" in c else {}),
        })
    m, sem = an.mean_sem(p["nauc"] for p in per_seed)
    sem = sem if len(per_seed) > 1 else math.nan  # one seed: SEM undefined, NaN as the study JSONs have it
    return {"seeds": per_seed, "nauc_mean": m, "nauc_sem": sem, "nauc_span_env_steps": span}


def from_metrics(pairs: list[str], args: argparse.Namespace, out: Path) -> None:
    """Study JSON from finished or cut runs' metrics.jsonl files (K=path each), with each run's config.json
    where it lies beside its metrics. The nAUC span is --env-steps, which must not exceed the last evaluation
    every seed of every K reached."""
    args.title_note = f"{args.device_name or ''}, from the runs' metrics; shown to {args.env_steps} env steps"
    doc: dict = {"benchmark": f"{args.task}_study", "command": " ".join(["python", *sys.argv]),
                 "device": args.device_name, "date": utc_date(), "git_commit": git_commit(),
                 "settings": {"threshold": args.threshold, "env_steps": args.env_steps},
                 "K": {}, "source": "the runs' metrics.jsonl", "run_configs": {}}
    for pair in pairs:
        config = Path(pair.split("=", 1)[1]).with_name("config.json")
        if config.is_file():
            doc["run_configs"][pair.split("=", 1)[0]] = json.loads(config.read_text())
    curves: dict[int, dict] = {}
    for pair in pairs:
        k, path = pair.split("=", 1)
        ev = _eval_curves(Path(path), metrics_file=True)
        curves[int(k)] = {s: {kk: v[c["steps"] <= args.env_steps] for kk, v in c.items() if kk != "clock"}
                          for s, c in ev.items()}
        doc["K"][k] = _k_entry(ev, args, args.env_steps)

    def flush() -> None:
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, out)

    _finish(doc, curves, args, out, flush)


def _finish(doc: dict, curves: dict, args: argparse.Namespace, out: Path, flush) -> None:
    ks = sorted(doc["K"], key=int)
    if "1" in doc["K"] and len(ks) > 1:
        hi = ks[-1]
        base = doc["K"]["1"]["nauc_mean"]
        doc[f"nauc_ratio_K{hi}_over_K1"] = doc["K"][hi]["nauc_mean"] / base if base > 0 else None
    png = out.with_name(out.stem + "_curves.png")
    doc["figures"] = [png.name]
    flush()
    _plot(curves, args, png)
    print(json.dumps({k: v for k, v in doc.items() if k != "K"}, indent=1))
    for K, d in doc["K"].items():
        print(K, json.dumps([{k: v for k, v in s.items() if k != "curve"} for s in d["seeds"]]),
              "nAUC", d["nauc_mean"], "+-", d["nauc_sem"])


def combine(paths: list[str], out: Path, span: float | None = None) -> None:
    """Merge study JSONs: K entries from separate calls, and seeds of one K from separate single-seed runs
    (possibly on different devices; each seed keeps its file's device). Every seed's figures are recomputed
    over one common nAUC span: `span`, or the shortest span among the files."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    spans = [e["nauc_span_env_steps"] for d in docs for e in d["K"].values()]
    span = float(span if span is not None else min(spans))
    if span > min(spans):
        raise SystemExit(f"--span={span:g} is invalid; allowed: <= {min(spans):g}, the shortest run merged")
    ev: dict[int, dict[int, dict]] = {}
    devices: dict[tuple[int, int], str] = {}
    for path, d in zip(paths, docs, strict=True):
        for K, entry in d["K"].items():
            for s in entry["seeds"]:
                if s["seed"] in ev.get(int(K), {}):
                    raise SystemExit(f"seed {s['seed']} of K={K} is in two files (the second: {path}); "
                                     "allowed: each seed of a K once")
                c = {"steps": np.asarray(s["curve"]["env_steps"], float),
                     "wall": np.asarray(s["curve"]["wall_s"], float),
                     "success": np.asarray(s["curve"]["eval_success"], float)}
                if "clock_at_last_eval_s" in s and c["steps"][-1] <= span:  # the clock is at the run's last eval
                    c["clock"] = s["clock_at_last_eval_s"]
                ev.setdefault(int(K), {})[s["seed"]] = c
                devices[int(K), s["seed"]] = d.get("device")
    names = sorted({d.get("device") for d in docs})
    doc = {**docs[0], "command": " ".join(["python", *sys.argv]), "K": {},
           "device": names[0] if len(names) == 1 else " + ".join(map(str, names)),
           "date": max(d["date"] for d in docs), "combined_from": [Path(p).name for p in paths]}
    doc.pop("git_commit", None)  # the merged runs' commits stay in their own files
    args = argparse.Namespace(**doc["settings"])
    args.seeds = max(len(v) for v in ev.values())
    args.title_note = f"merged runs, nAUC over [0, {span:g}]"
    curves: dict[int, dict] = {}
    for K, per_seed in sorted(ev.items()):
        entry = _k_entry(per_seed, args, span)
        for s in entry["seeds"]:
            s["device"] = devices[K, s["seed"]]
        doc["K"][str(K)] = entry
        curves[K] = {sd: {k: v[c["steps"] <= span] for k, v in c.items() if k != "clock"}
                     for sd, c in per_seed.items()}

    def flush() -> None:
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, out)

    _finish(doc, curves, args, out, flush)


def _plot(curves: dict, args: argparse.Namespace, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, (K, ev) in enumerate(sorted(curves.items())):
        for ax, key, label in ((axes[0], "steps", "env steps"), (axes[1], "wall", "wall-clock (s)")):
            xs = [c[key] for c in ev.values()]
            ys = [c["success"] for c in ev.values()]
            grid = np.linspace(max(x[0] for x in xs), min(x[-1] for x in xs), 50)
            m, sem = an.curves_mean_sem(xs, ys, grid)
            ax.plot(grid, m, color=f"C{i}", label=f"K={K}" + (" (SERL)" if K == 1 else f", W={args.width}"))
            ax.fill_between(grid, m - sem, m + sem, color=f"C{i}", alpha=0.25)
            ax.set_xlabel(label)
            ax.set_ylabel("eval success (mean +- SEM)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
    axes[0].axhline(args.threshold, color="grey", lw=0.8, ls="--")
    axes[0].legend()
    note = getattr(args, "title_note", "")
    fig.suptitle(f"{args.task}: {args.seeds} seeds per K" + (f" ({note})" if note else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
