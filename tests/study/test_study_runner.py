"""A tiny CPU study end to end (2 K x 2 W x 2 seeds of the state-only reach task): one compile for every
program, results written, a killed study resumed without redoing finished programs, CLI errors."""

import json
import shutil

import numpy as np
import pytest

from symmgrid_mjx import cli
from symmgrid_mjx.study import StudyConfig, run_study, train_config
from symmgrid_mjx.study import report as study_report

TINY = {"env.cameras": (), "run.num_worlds": 2, "run.batch_size": 32, "run.updates_per_iter": 8,
        "run.steps_per_update": 4, "run.env_steps": 96, "run.eval_every": 48, "run.eval_episodes": 4,
        "run.learning_starts": 16, "run.online_capacity": 2000, "run.demo_capacity": 400, "run.num_demos": 2}
STUDY = StudyConfig(task="peg_reach", K=(1, 3), width=(0.05, 0.1), seeds=2, parallel_runs=3)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    d = tmp_path_factory.mktemp("study") / "s"
    base = train_config(STUDY, TINY, "cpu")
    result = run_study(STUDY, base, d, progress=False, log=lambda s: None)
    return d, base, result


def test_every_run_is_trained_in_one_compile_and_summarised(tiny_study):
    d, base, result = tiny_study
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
    d, _, result = tiny_study
    by = {(c["K"], c["width"], c["seed"]): c for c in result["curves"]}
    assert by[(1, 0.05, 0)]["success"][0] == by[(3, 0.05, 0)]["success"][0]  # same seed: same untrained policy
    rows = [json.loads(x) for x in (d / "programs" / "p000" / "metrics.jsonl").read_text().splitlines()]
    losses = {r["K"]: r["critic_loss"] for r in rows if "critic_loss" in r and r["seed"] == 0 and r["width"] == 0.05}
    assert losses[1] != losses[3]


def test_a_killed_study_resumes_without_redoing_finished_programs(tiny_study, tmp_path):
    d0, base, result = tiny_study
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
    again = run_study(STUDY, base, d, resume=True, progress=False, log=lambda s: None)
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
])
def test_study_cli_errors_are_one_line_exit_2(argv, match, capsys):
    assert cli.main(["study", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err and "Traceback" not in err
