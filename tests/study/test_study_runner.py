"""A tiny CPU study end to end (2 K x 2 W x 2 seeds of the state-only reach task): one compile for every
program, results written, a killed study resumed without redoing finished programs, CLI errors."""

import json
import shutil

import numpy as np
import pytest

from symmgrid_mjx import cli
from symmgrid_mjx.study import StudyConfig, run_study, train_config
from symmgrid_mjx.study import report as study_report
from symmgrid_mjx.training import programs

TINY = {"env.cameras": (), "run.num_worlds": 2, "run.batch_size": 32, "run.updates_per_iter": 8,
        "run.steps_per_update": 4, "run.env_steps": 96, "run.eval_every": 48, "run.eval_episodes": 4,
        "run.learning_starts": 16, "run.online_capacity": 2000, "run.demo_capacity": 400, "run.num_demos": 2,
        "agent.network.hidden_dims": (64, 64)}  # 64-wide MLPs (SERL's 256): each program's updates ~3x faster
STUDY = StudyConfig(task="peg_reach", K=(1, 3), width=(0.05, 0.1), seeds=2, parallel_runs=3)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    """The study, and the one `Trainer` it compiled (caught where run_study builds it), for the resume test."""
    d = tmp_path_factory.mktemp("study") / "s"
    base = train_config(STUDY, TINY, "cpu")
    made = []
    build = programs.Trainer
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(programs, "Trainer", lambda setup: made.append(build(setup)) or made[-1])
        result = run_study(STUDY, base, d, progress=False, log=lambda s: None)
    assert len(made) == 1  # one compile for both programs
    return d, base, result, made[0]


def test_every_run_is_trained_in_one_compile_and_summarised(tiny_study):
    d, base, result, _ = tiny_study
    state = json.loads((d / "study.json").read_text())
    assert len(STUDY.programs()) == 2 and result["runs"] == len(STUDY.runs()) == 6
    assert state["trace_counts"]["train"] == 1  # both programs ran the same executable
    for name in ("results.json", "results.csv", "grid.json", "table.md", "heatmap.png", "curves.png"):
        assert (d / name).stat().st_size > 0
    rows = {(r["K"], r["width"]): r for r in result["grid"]}
    assert set(rows) == {(1, 0.05), (1, 0.1), (3, 0.05), (3, 0.1)}  # K = 1, trained once, under both widths
    assert rows[(1, 0.05)]["nauc_standard_mean"] == rows[(1, 0.1)]["nauc_standard_mean"]
    curves = study_report.load_curves(d)
    assert sorted((c.K, c.width, c.seed) for c in curves) == sorted(STUDY.runs())
    for c in curves:  # evaluations at 0, every 48 env steps and at the end, counted in learner steps too
        assert c.env_steps[0] == 0 and c.env_steps[-1] >= base.run.env_steps
        assert np.all(np.diff(c.learner_steps) >= 0) and c.learner_steps[-1] > 0


def test_k_and_w_are_per_run_data(tiny_study):
    """Runs of one program that share a seed start alike but differ once K changes the sampled copies."""
    d, _, result, _ = tiny_study
    by = {(c["K"], c["width"], c["seed"]): c for c in result["curves"]}
    assert by[(1, 0.05, 0)]["success"][0] == by[(3, 0.05, 0)]["success"][0]  # same seed: same untrained policy
    rows = [json.loads(x) for x in (d / "programs" / "p000" / "metrics.jsonl").read_text().splitlines()]
    losses = {r["K"]: r["critic_loss"] for r in rows if "critic_loss" in r and r["seed"] == 0 and r["width"] == 0.05}
    assert losses[1] != losses[3]


def test_a_killed_study_resumes_without_redoing_finished_programs(tiny_study, tmp_path, monkeypatch):
    d0, base, result, trainer = tiny_study
    d = tmp_path / "s"
    shutil.copytree(d0, d)
    p0 = (d / "programs" / "p000" / "metrics.jsonl").read_bytes()
    p1 = d / "programs" / "p001"
    (p1 / "done.json").unlink()  # as if killed while p001 ran: a torn metrics file, no done marker
    (p1 / "metrics.jsonl").write_bytes((p1 / "metrics.jsonl").read_bytes()[:100])
    for name in ("results.json", "table.md"):
        (d / name).unlink()
    with pytest.raises(ValueError, match="already holds a study"):
        run_study(STUDY, base, d, progress=False, log=lambda s: None)
    assert cli.main(["study", "--report", str(d)]) == 0  # what is finished so far, training nothing
    partial = json.loads((d / "results.json").read_text())
    assert (partial["runs"], partial["runs_planned"]) == (3, 6) and (d / "table.md").is_file()
    assert [c["success"] for c in partial["curves"]] == [c["success"] for c in result["curves"][:3]]
    # The resumed study builds its Trainer for p001; it gets the first study's compiled one (the programs differ
    # only in K, W and seed, which are data; runner.run refuses a trainer of another config), saving a compile.
    # That a fresh compile gives the same results is the two-process test's (two new processes).
    setups = []
    monkeypatch.setattr(programs, "Trainer", lambda setup: setups.append(setup) or trainer)
    again = run_study(STUDY, base, d, resume=True, progress=False, log=lambda s: None)
    assert [s.cfg.run.run_dir for s in setups] == [str(p1)]  # one Trainer, for the unfinished program only
    assert (d / "programs" / "p000" / "metrics.jsonl").read_bytes() == p0  # kept, not retrained
    assert (p1 / "done.json").is_file()
    assert [c["success"] for c in again["curves"]] == [c["success"] for c in result["curves"]]  # seeded: same


@pytest.mark.parametrize("argv, match", [
    (["--K", ""], "--K is empty"),
    (["--K", "0,3"], "--K value 0 is invalid"),
    (["--width", "0.1,-0.2"], "--width value -0.2 is invalid"),
    (["--width", "0"], "--width value 0.0 is invalid"),
    (["--seeds", "0"], "--seeds=0 is invalid"),
    (["--K", "a"], "--K='a' is invalid"),
    (["--task", "nope"], "nope"),
    (["--resume", "/nonexistent/study"], "is invalid; allowed: a study directory"),
    (["--report", "/nonexistent/study"], "--report '/nonexistent/study' is invalid; allowed: a study directory"),
    (["--report", "/nonexistent/study", "--K", "1"], "allowed with it: nothing else"),
])
def test_study_cli_errors_are_one_line_exit_2(argv, match, capsys):
    assert cli.main(["study", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err and "Traceback" not in err


def _tiny_argv(study_dir) -> list[str]:
    from symmgrid_mjx.training.config import flag_of

    argv = ["study", "--task", STUDY.task, "--K", "1,3", "--width", "0.05,0.1", "--seeds", "2", "--parallel-runs", "3",
            "--study-dir", str(study_dir), "--no-progress", "--profile", "cpu"]
    for path, v in TINY.items():
        argv += [flag_of(path), ",".join(map(str, v)) if isinstance(v, tuple) else str(v)]
    return argv


@pytest.mark.slow
def test_two_processes_split_the_grid_and_give_the_one_process_results(tiny_study, tmp_path):
    """jax.distributed on CPU (gloo): two local processes, one per program, write what one process wrote."""
    import os
    import socket
    import subprocess
    import sys

    _, _, result, _ = tiny_study
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    d = tmp_path / "s"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"XLA_FLAGS": os.environ.get("XLA_FLAGS", "")}
    procs = [subprocess.Popen([sys.executable, "-m", "symmgrid_mjx", *_tiny_argv(d), "--num-processes", "2",
                               "--process-id", str(i), "--coordinator", f"127.0.0.1:{port}", "--compile-cache", "off"],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    outs = [o[-3000:] for o in outs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "process 0 of 2: programs [0]" in outs[0] and "process 1 of 2: programs [1]" in outs[1]
    done = [json.loads((d / "programs" / f"p{i:03d}" / "done.json").read_text()) for i in range(2)]
    assert [x["process"] for x in done] == [0, 1]
    two = json.loads((d / "results.json").read_text())
    assert [c["success"] for c in two["curves"]] == [c["success"] for c in result["curves"]]
    assert [(r["K"], r["width"], r["nauc_standard_mean"]) for r in two["grid"]] == \
        [(r["K"], r["width"], r["nauc_standard_mean"]) for r in result["grid"]]


def test_the_benchmark_record_renders_in_results_md(tiny_study, tmp_path):
    """benchmarks/prestudy.py's JSON (the fields the issue names) and its RESULTS.md section, from a study dir."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(root / "benchmarks"))
    import prestudy

    src, _, _, _ = tiny_study
    d = tmp_path / "study"
    shutil.copytree(src, d)
    for i, day in enumerate(("2026-01-02T03:04:05+00:00", "2026-01-03T03:04:05+00:00")):
        p = d / "programs" / f"p{i:03d}" / "done.json"
        done = json.loads(p.read_text())
        assert done["device"].startswith("cpu (") and done["finished"][:2] == "20"  # what the runner recorded
        p.write_text(json.dumps({**done, "device": "NVIDIA H100 80GB HBM3", "finished": day}))  # trained elsewhere
    out = prestudy.record(d, "cpu", ["--K", "1,3"], out=tmp_path / "results" / "prestudy_peg_reach_cpu.json")
    doc = json.loads(out.read_text())
    assert {"device", "regime", "runs", "env_steps", "wallclock_s"} <= set(doc) and doc["runs"] == 6
    assert doc["device"] == "NVIDIA H100 80GB HBM3" and doc["date"] == "2026-01-03"  # not this machine's
    assert doc["command"] == f"python benchmarks/prestudy.py --study-dir {d} --device-tag cpu -- --K 1,3"
    assert all(len(g["nauc"]) == 2 for g in doc["grid"])  # per (K, W): the per-seed nAUC
    md = tmp_path / "RESULTS.md"
    r = subprocess.run([sys.executable, str(root / "benchmarks" / "report.py"), "--results", str(out.parent),
                        "--out", str(md)], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    text = md.read_text()
    assert "K x width pre-study" in text and text.count("| peg_reach, robot | 3 |") == 2
    assert "| peg_reach, robot | 1 |" in text
    assert "prestudy_peg_reach_cpu_curves.png" in doc["figures"] and (out.parent / doc["figures"][0]).is_file()
