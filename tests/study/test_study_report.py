"""A study's results from synthetic metrics rows (no training): a reset-free relocation grid's per-direction
eval keys and training-success rows reach the summary, table, curves and the paper side-by-side; a peg grid
written the same way gives the results it always gave (no new keys)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from symmgrid_mjx.study import analysis as an
from symmgrid_mjx.study import report
from symmgrid_mjx.study.grid import StudyConfig
from symmgrid_mjx.training.config import TrainConfig

EVAL_STEPS = np.array([0, 2000, 4000, 6000, 8000, 10_000.0])
TRAIN_STEPS = np.arange(500, 10_001, 500.0)
RATIO = TrainConfig().agent.critic_actor_ratio


def _forward(K: int, seed: int) -> np.ndarray:
    return np.clip(EVAL_STEPS / 10_000 * (0.5 + 0.15 * K ** 0.5 + 0.05 * seed), 0, 1)


def _backward(K: int, seed: int) -> np.ndarray:
    return np.clip(EVAL_STEPS / 10_000 * (0.3 + 0.1 * K ** 0.5 + 0.1 * seed), 0, 1)


def _train(K: int, seed: int) -> np.ndarray:
    """Rises 0.1 per 1000 env steps from a start that depends on K and seed; K=1 seed 2 stays below 0.6."""
    start = 1000 + 1500 * seed - 2000 * (K > 1)
    y = np.clip((TRAIN_STEPS - start) / 10_000, 0, 1)
    return np.minimum(y, 0.55) if (K, seed) == (1, 2) else y


def _write_study(d: Path, study: StudyConfig, relocation: bool) -> Path:
    (d / "programs" / "p000").mkdir(parents=True)
    (d / "study.json").write_text(json.dumps({"study": study.to_dict(), "train": TrainConfig().to_dict(),
                                              "wall_s": 12.0, "programs": {}}))
    runs = study.programs()[0]
    (d / "programs" / "p000" / "done.json").write_text(json.dumps({"runs": runs, "real_runs": study.real_runs(0)}))
    rows = []
    for i, (K, w, seed) in enumerate(runs):
        ids = {"run": i, "K": K, "width": w, "seed": seed}
        fw, bw, tr = _forward(K, seed), _backward(K, seed), _train(K, seed)
        for j, s in enumerate(TRAIN_STEPS):  # train rows, as training/runner.py writes them
            row = {**ids, "env_steps": int(s), "updates": int(2 * s), "wall_s": float(s / 10),
                   "episodes": int(s // 100), "robot_minutes": s / 600, "train_success": float(tr[j]),
                   "false_positives": 0, "critic_loss": 1.0}
            if relocation:
                row.update(train_success_forward=float(tr[j]), train_success_backward=float(tr[j]),
                           updates_forward=int(2 * s), updates_backward=int(2 * s))
            rows.append(row)
        for j, s in enumerate(EVAL_STEPS):  # eval rows
            row = {**ids, "env_steps": int(s), "updates": int(2 * s), "episodes": int(s // 100),
                   "wall_s": float(s / 10 + 1), "robot_minutes": s / 600, "eval_episodes": 50}
            if relocation:
                row.update(eval_success=float((fw[j] + bw[j]) / 2), eval_success_forward=float(fw[j]),
                           eval_success_backward=float(bw[j]), eval_episode_len_forward=80.0,
                           eval_episode_len_backward=90.0, eval_goal_distance_forward=0.01,
                           eval_goal_distance_backward=0.02)
            else:
                row.update(eval_success=float(fw[j]), eval_episode_len=80.0, eval_goal_distance=0.01)
            rows.append(row)
    rows.sort(key=lambda r: (r["env_steps"], "eval_success" in r))
    (d / "programs" / "p000" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


RELOCATION = StudyConfig(task="object_relocation", K=(1, 3), width=(0.175, 0.3), seeds=3)


def _sem(v) -> float:
    return float(np.std(v, ddof=1) / np.sqrt(len(v)))


def _first_at(threshold: float, y: np.ndarray) -> float | None:
    for s, v in zip(TRAIN_STEPS, y, strict=True):
        if v >= threshold:
            return float(s)
    return None


def test_relocation_directions_and_training_success_reach_the_results(tmp_path) -> None:
    d = _write_study(tmp_path / "s", RELOCATION, relocation=True)
    res = report.write_results(d)
    assert res["runs"] == 9
    by = {(r["K"], r["width"]): r for r in res["grid"]}
    assert set(by) == {(1, 0.175), (3, 0.175), (1, 0.3), (3, 0.3)}
    for (K, _), row in by.items():
        assert row["directions"] == ["forward", "backward"]
        fw = [_forward(K, s)[-1] for s in range(3)]
        bw = [_backward(K, s)[-1] for s in range(3)]
        assert row["final_success_forward_mean"] == pytest.approx(np.mean(fw))
        assert row["final_success_forward_sem"] == pytest.approx(_sem(fw))
        assert row["final_success_backward_mean"] == pytest.approx(np.mean(bw))
        assert row["final_success_backward_sem"] == pytest.approx(_sem(bw))
        assert row["final_success_mean"] == pytest.approx(np.mean([(f + b) / 2 for f, b in zip(fw, bw, strict=True)]))
        steps = [_first_at(0.6, _train(K, s)) for s in range(3)]
        reached = [s for s in steps if s is not None]
        assert row["train_threshold"] == 0.6 and row["train_n_reached"] == len(reached)
        assert [p["train_steps_to_threshold"] for p in row["per_seed"]] == steps
        assert row["train_steps_to_threshold_mean"] == pytest.approx(np.mean(reached))
        assert row["train_steps_to_threshold_sem"] == pytest.approx(_sem(reached))
    assert by[1, 0.175]["train_n_reached"] == 2 and by[3, 0.175]["train_n_reached"] == 3
    assert by[3, 0.175]["train_steps_to_threshold_mean"] < by[1, 0.175]["train_steps_to_threshold_mean"]

    table = (d / "table.md").read_text().splitlines()
    assert "final forward success" in table[0] and "final backward success" in table[0]
    assert "env steps to 60% training success (reached)" in table[0]
    assert table[0].count("|") == table[2].count("|") and "(2/3)" in table[2].split("|")[-2]
    assert "final_success_backward_sem" in (d / "results.csv").read_text().splitlines()[0]

    rec = next(c for c in res["curves"] if (c["K"], c["seed"]) == (3, 1) and c["width"] == 0.3)
    assert rec["direction_success"]["backward"] == pytest.approx(list(_backward(3, 1)))
    assert rec["train_env_steps"] == list(TRAIN_STEPS) and rec["train_success"] == pytest.approx(list(_train(3, 1)))
    again = an.RunCurve.from_mapping(rec)  # results.json's curve reads back
    assert again.directions == ("forward", "backward") and again.has_train_curve

    comp = {r["quantity"].split(" (")[0]: r for r in res["paper"]}
    fwd = comp["forward eval success at 10000 env steps"]
    assert (fwd["paper_serl"], fwd["paper_symmgrid"]) == (0.747, 0.993)
    assert fwd["ours_K1"] == pytest.approx(by[1, 0.175]["final_success_forward_mean"])
    assert fwd["ours_K3"] == pytest.approx(by[3, 0.175]["final_success_forward_mean"])
    bwd = comp["backward eval success at 10000 env steps"]
    assert (bwd["paper_serl"], bwd["paper_symmgrid"]) == (0.793, 0.953)
    assert bwd["ours_ratio"] == pytest.approx(bwd["ours_K3"] / bwd["ours_K1"])
    tr = comp["env steps to 60% training success"]
    assert (tr["paper_serl"], tr["paper_symmgrid"]) == (10_000, 5_851)
    assert tr["paper_ratio"] == pytest.approx(10_000 / 5_851)
    assert tr["ours_ratio"] == pytest.approx(by[1, 0.175]["train_steps_to_threshold_mean"]
                                             / by[3, 0.175]["train_steps_to_threshold_mean"])
    assert "reached 2/3 (K=1), 3/3 (K=3)" in tr["ours_note"]
    nauc = comp["nAUC ratio, paper form"]
    assert (nauc["paper_serl"], nauc["paper_symmgrid"], nauc["paper_ratio"]) == (0.191, 0.494, 2.59)
    assert nauc["paper_ratio"] == pytest.approx(0.494 / 0.191, abs=0.005)  # the paper's two figures agree
    assert "averaged over forward and backward" in nauc["ours_note"]

    with Image.open(d / "curves.png") as im:
        h_reloc = im.size[1]
    peg = _write_study(tmp_path / "peg", StudyConfig(task="peg_insert", K=(1, 3), width=(0.175, 0.3), seeds=3),
                       relocation=False)
    report.write_results(peg)
    with Image.open(peg / "curves.png") as im:
        assert h_reloc > 2 * im.size[1]  # eval, forward, backward and training rows of panels vs one


TODAY_ROW_KEYS = set(an.SCALAR_COLUMNS) | {"seeds", "per_seed"}
TODAY_SEED_KEYS = {"seed", "steps_to_threshold", "robot_minutes_to_threshold", "wallclock_to_threshold_s",
                   "nauc_standard", "nauc_paper", "final_success"}
TODAY_CURVE_KEYS = {"K", "width", "seed", "env_steps", "learner_steps", "success", "episodes", "wall_s"}
TODAY_HEADER = ("| K | W (m) | seeds | env steps to 90% (reached) | robot min to 90% | wall-clock s to 90% | nAUC | "
                "nAUC ratio vs K=1 [95% CI] | nAUC, paper form | ratio, paper form | final success |")


def test_peg_rows_give_todays_results(tmp_path) -> None:
    """Peg's metrics (train rows included) give no per-direction or training keys, and the figures of the
    eval rows alone."""
    study = StudyConfig(task="peg_insert", K=(1, 27), width=(0.1, 0.3), seeds=3)
    d = _write_study(tmp_path / "s", study, relocation=False)
    res = report.write_results(d)
    for row in res["grid"]:
        assert set(row) == TODAY_ROW_KEYS
        assert all(set(p) == TODAY_SEED_KEYS for p in row["per_seed"])
    assert all(set(c) == TODAY_CURVE_KEYS for c in res["curves"])
    assert (d / "table.md").read_text().splitlines()[0] == TODAY_HEADER
    assert (d / "results.csv").read_text().splitlines()[0].split(",") == [
        c for c in an.SCALAR_COLUMNS if c in res["grid"][0]]
    # the same rows as summarising the eval curves built here from the written arrays
    by_hand = [an.RunCurve(K=K, width=w, seed=s, env_steps=EVAL_STEPS, learner_steps=2 * EVAL_STEPS / RATIO,
                           success=_forward(K, s), episodes=EVAL_STEPS // 100, wall_s=EVAL_STEPS / 10 + 1)
               for K, w0, s in study.runs() for w in (study.width if K == 1 else (w0,))]
    assert an.jsonable(an.summarize(by_hand, threshold=0.9)) == res["grid"]
    comp = res["paper"]
    assert [r["quantity"].split(" (")[0] for r in comp] == [
        "minutes to eval 90%", "env steps to eval 90%", "nAUC ratio, paper form", "nAUC ratio, standard form"]
    assert comp[2]["paper_serl"] is None and comp[2]["paper_ratio"] == 1.22


def test_relocation_without_the_paper_grid_is_unavailable_not_an_error(tmp_path) -> None:
    d = _write_study(tmp_path / "s", StudyConfig(task="object_relocation", K=(1, 9), width=(0.3,), seeds=2),
                     relocation=True)
    res = report.write_results(d)
    assert "needs rows K=1 and K=3 at W=0.175" in res["paper"]["unavailable"]
    assert all("train_steps_to_threshold_mean" in r and "final_success_forward_mean" in r for r in res["grid"])


def _write_train_run(d: Path, K: int, seeds: tuple[int, ...]) -> Path:
    """A `train` run's directory as training/runner.py writes it: config.json, and rows keyed by seed (no run)."""
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(TrainConfig().with_overrides(
        {"symmetry.K": K, "symmetry.width": 0.3}).to_dict()))
    rows = []
    for seed in seeds:
        for s, y in zip(EVAL_STEPS, _forward(K, seed), strict=True):
            rows.append({"seed": seed, "env_steps": int(s), "updates": int(2 * s), "episodes": int(s // 100),
                         "wall_s": float(s / 10 + 1), "eval_success": float(y)})
            rows.append({"seed": seed, "env_steps": int(s) + 1, "updates": int(2 * s), "episodes": int(s // 100),
                         "wall_s": float(s / 10 + 2), "train_success": 0.0})
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


def test_a_train_runs_curves_and_its_benchmark_record(tmp_path) -> None:
    import sys

    k27 = _write_train_run(tmp_path / "k27", 27, (0, 1))
    curves = report.train_run_curves(k27)
    assert [(c.K, c.width, c.seed) for c in curves] == [(27, 0.3, 0), (27, 0.3, 1)]
    np.testing.assert_allclose(curves[1].success, _forward(27, 1))
    np.testing.assert_allclose(curves[0].learner_steps, 2 * EVAL_STEPS / RATIO)
    with pytest.raises(ValueError, match=r"^run directory .* is invalid; allowed: a train run's directory"):
        report.train_run_curves(tmp_path)

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import train_run

    k1 = _write_train_run(tmp_path / "k1", 1, (0, 1))
    out = tmp_path / "res" / "train_run_peg_insert_cpu.json"
    assert train_run.main(["--run-dir", str(k1), "--run-dir", str(k27), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    rows = {r["K"]: r for r in doc["grid"]}
    want = [an.steps_to_threshold(EVAL_STEPS, _forward(27, s)) for s in (0, 1)]
    assert rows[27]["steps_to_threshold_mean"] == pytest.approx(np.mean(want))
    naucs = {K: np.mean([an.nauc_standard(EVAL_STEPS, _forward(K, s)) for s in (0, 1)]) for K in (1, 27)}
    assert rows[27]["nauc_ratio"] == pytest.approx(naucs[27] / naucs[1])
    assert doc["run_wall_s"][str(k27)] == pytest.approx(EVAL_STEPS[-1] / 10 + 1)
    assert (out.parent / doc["figures"][0]).is_file()
