"""The pre-study's analysis on hand-computed curves: both nAUC forms, threshold crossing and robot
minutes, mean and SEM (of values and of curves on a grid), the bootstrap ratio CI, summary rows of a
2 K x 2 W x 3 seed set, the paper side-by-side, tables and errors."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from symmgrid_mjx.study import analysis as an


def test_nauc_standard_hand_computed() -> None:
    # trapezoids 10*(0+0.5)/2 + 10*(0.5+1)/2 + 20*1 = 2.5 + 7.5 + 20 = 30 over a span of 40
    x, y = [0, 10, 20, 40], [0.0, 0.5, 1.0, 1.0]
    assert an.nauc_standard(x, y) == pytest.approx(30 / 40)
    # a triangle-free plateau off the origin: span (x_end - x0), not x_end, normalises
    assert an.nauc_standard([100, 200], [1.0, 1.0]) == pytest.approx(1.0)
    # sub-span [5, 30]: y(5)=0.25, y(30)=1 -> 5*(0.25+0.5)/2 + 7.5 + 10*1 = 19.375 over 25
    assert an.nauc_standard(x, y, 5, 30) == pytest.approx(19.375 / 25)
    assert an.nauc_standard(x, [0.0] * 4) == 0.0


def test_nauc_paper_hand_computed() -> None:
    # triangle 0 -> 0.5 over [0, 10], then flat: area 2.5 + 5 = 7.5; / (x_end 20 * max 0.5) = 0.75
    assert an.nauc_paper([0, 10, 20], [0.0, 0.5, 0.5]) == pytest.approx(7.5 / (20 * 0.5))
    # x0 is not subtracted: [10, 20] at 1.0 has area 10, / (20 * 1) = 0.5 (the standard form gives 1.0)
    assert an.nauc_paper([10, 20], [1.0, 1.0]) == pytest.approx(0.5)
    assert an.nauc_standard([10, 20], [1.0, 1.0]) == pytest.approx(1.0)
    assert an.nauc_paper([0, 10], [0.0, 0.0]) == 0.0  # max(y) == 0


def test_seed_mean_curve_groups_by_exact_x() -> None:
    x, y = an.seed_mean_curve([[0, 10, 20], [0, 10, 20]], [[0.0, 0.2, 0.4], [0.0, 0.4, 1.0]])
    np.testing.assert_allclose(x, [0, 10, 20])
    np.testing.assert_allclose(y, [0.0, 0.3, 0.7])
    x, y = an.seed_mean_curve([[0, 10], [0, 20]], [[0.2, 0.4], [0.6, 1.0]])  # the reference's groupby mean
    np.testing.assert_allclose(x, [0, 10, 20])
    np.testing.assert_allclose(y, [0.4, 0.4, 1.0])


def test_steps_to_threshold_and_robot_minutes() -> None:
    x, y = [0, 1000, 2000, 3000], [0.0, 0.5, 0.9, 1.0]
    assert an.steps_to_threshold(x, y) == 2000.0  # >= counts, no interpolation
    assert an.steps_to_threshold(x, y, threshold=0.95) == 3000.0
    assert an.steps_to_threshold(x, [0.0, 0.5, 0.89, 0.8]) is None
    assert an.steps_to_threshold([0.0, 1.5, 3.0, 4.5], [0.0, 0.6, 0.95, 0.8], 0.6) == 1.5  # any x: wall-clock s
    assert an.SERL_RESET_S == pytest.approx(0.5 + 1.0 + 0.5 + 1.5)
    # 6000 env steps at 10 Hz = 10 min; 40 episodes x 3.5 s = 140 s
    assert an.robot_minutes(6000, 40) == pytest.approx(10.0 + 140 / 60)
    assert an.robot_minutes(6000, 40, reset_s=0.0) == pytest.approx(10.0)
    run = an.RunCurve(K=1, width=0.3, seed=0, env_steps=[0, 3000, 6000], learner_steps=[0, 100, 200],
                       success=[0.0, 0.4, 0.95], episodes=[0, 20, 40])
    assert an.robot_minutes_to_threshold(run) == pytest.approx(10.0 + 40 * 3.5 / 60)
    assert an.robot_minutes_to_threshold(run, threshold=0.4, reset_s=2.0) == pytest.approx(5.0 + 20 * 2.0 / 60)
    assert an.robot_minutes_to_threshold(run, threshold=0.99) is None
    assert an.wallclock_to_threshold(run) is None  # no wall-clock recorded
    timed = an.RunCurve.from_mapping({**run.to_dict(), "wall_s": [30.0, 90.0, 150.0]})
    assert an.wallclock_to_threshold(timed) == 150.0 and an.wallclock_to_threshold(timed, threshold=0.4) == 90.0
    assert an.RunCurve.from_mapping(timed.to_dict()).wall_s.tolist() == [30.0, 90.0, 150.0]
    row = an.summarize([timed, an.RunCurve.from_mapping({**timed.to_dict(), "seed": 1, "wall_s": [10, 20, 50]})])[0]
    assert row["wallclock_to_threshold_s_mean"] == pytest.approx(100.0)
    assert row["wallclock_to_threshold_s_sem"] == pytest.approx(50.0)
    # a grid stopped before any update: the paper form has no normaliser, the rest is summarised
    idle = [an.RunCurve.from_mapping({**run.to_dict(), "K": k, "learner_steps": [0, 0, 0]}) for k in (1, 3)]
    rows = an.summarize(idle)
    assert [r["nauc_paper"] for r in rows] == [None, None] and rows[1]["nauc_paper_ratio"] is None
    assert rows[1]["nauc_ratio"] == pytest.approx(1.0)


def test_mean_sem() -> None:
    mean, sem = an.mean_sem([1.0, 2.0, 3.0, 6.0])
    assert mean == 3.0 and sem == pytest.approx(math.sqrt(14 / 3) / 2)  # std ddof=1 = sqrt(14/3), n = 4
    assert an.mean_sem([1.0, None, 3.0]) == (2.0, pytest.approx(1.0))  # None (never reached) is left out
    assert an.mean_sem([0.7]) == (0.7, 0.0)
    assert an.mean_sem([None]) == (None, None)


def test_curves_mean_sem_interpolates_on_grid() -> None:
    mean, sem = an.curves_mean_sem([[0, 10], [0, 20]], [[0.0, 1.0], [0.0, 1.0]], [0, 10, 20, 30])
    np.testing.assert_allclose(mean[:3], [0.0, 0.75, 1.0])  # at 10: seed 0 at 1.0, seed 1 at 0.5
    # at 10: std ddof=1 (0.5 / sqrt 2) / sqrt 2 = 0.25; at 20 only seed 1 covers it: SEM 0.0
    np.testing.assert_allclose(sem[:3], [0.0, 0.25, 0.0])
    assert math.isnan(mean[3]) and math.isnan(sem[3])  # no seed covers 30


def test_bootstrap_ratio_ci() -> None:
    r, lo, hi = an.bootstrap_ratio_ci([0.6] * 5, [0.4] * 5)
    assert (r, lo, hi) == (pytest.approx(1.5), pytest.approx(1.5), pytest.approx(1.5))  # constant: zero width
    a, b = [0.80, 0.82, 0.85, 0.78, 0.81], [0.40, 0.43, 0.38, 0.41, 0.42]
    r, lo, hi = an.bootstrap_ratio_ci(a, b, n_boot=4000, seed=3)
    assert r == pytest.approx(np.mean(a) / np.mean(b))
    assert 1.0 < lo <= r <= hi  # well separated: excludes 1, contains the estimate
    assert an.bootstrap_ratio_ci(a, b, n_boot=4000, seed=3) == (r, lo, hi)  # deterministic
    assert an.bootstrap_ratio_ci(a, b, n_boot=4000, seed=4) != (r, lo, hi)
    a, b = [0.3, 0.6, 0.9], [0.2, 0.5, 0.8]  # overlapping groups: interval straddles 1
    r, lo, hi = an.bootstrap_ratio_ci(a, b, level=0.9)
    assert lo < 1.0 < hi and lo <= r <= hi
    _, lo99, hi99 = an.bootstrap_ratio_ci(a, b, level=0.99)
    assert lo99 <= lo and hi <= hi99
    _, _, hi = an.bootstrap_ratio_ci([0.5, 0.5], [0.0, 0.4])  # a resampled b-mean of 0 -> unbounded
    assert hi == math.inf


def _synthetic() -> list[an.RunCurve]:
    """K in {1, 9} x W in {0.1, 0.3} x seeds {0, 1, 2}; 5 eval points 1000 env steps apart."""
    steps = np.array([0, 1000, 2000, 3000, 4000.0])
    base = {0: [0.0, 0.2, 0.5, 0.8, 0.9], 1: [0.0, 0.1, 0.4, 0.7, 0.8], 2: [0.0, 0.3, 0.6, 0.9, 1.0]}
    runs = []
    for K, lift in ((1, 0.0), (9, 0.1)):
        for W, dw in ((0.1, 0.0), (0.3, 0.05)):
            for seed, y in base.items():
                y = np.minimum(np.array(y) + np.where(steps > 0, lift + dw * K / 9, 0.0), 1.0)
                runs.append(an.RunCurve(K=K, width=W, seed=seed, env_steps=steps, learner_steps=steps / 4,
                                         success=y, episodes=steps / 50))
    return runs


def _trap(x, y) -> float:
    return sum((x[i + 1] - x[i]) * (y[i + 1] + y[i]) / 2 for i in range(len(x) - 1))


def test_summarize_synthetic_grid() -> None:
    runs = _synthetic()
    rows = an.summarize(runs, n_boot=2000)
    assert [(r["K"], r["width"]) for r in rows] == [(1, 0.1), (9, 0.1), (1, 0.3), (9, 0.3)]
    by = {(r["K"], r["width"]): r for r in rows}
    for (K, W), row in by.items():
        group = [c for c in runs if c.K == K and c.width == W]
        nauc = np.array([_trap(c.env_steps, c.success) / 4000 for c in group])
        assert row["n_seeds"] == 3 and row["seeds"] == [0, 1, 2]
        assert row["nauc_standard_mean"] == pytest.approx(nauc.mean())
        assert row["nauc_standard_sem"] == pytest.approx(np.std(nauc, ddof=1) / np.sqrt(3))
        final = np.array([c.success[-1] for c in group])
        assert row["final_success_mean"] == pytest.approx(final.mean())
        assert row["final_success_sem"] == pytest.approx(np.std(final, ddof=1) / np.sqrt(3))
        mean_curve = np.mean([c.success for c in group], axis=0)
        assert row["nauc_paper"] == pytest.approx(_trap(group[0].learner_steps, mean_curve)
                                                  / (1000 * mean_curve.max()))
        reached = [(c.env_steps[i], c.episodes[i]) for c in group
                   for i in [int(np.argmax(c.success >= 0.9))] if c.success[i] >= 0.9]
        assert row["n_reached"] == len(reached)
        steps = np.array([s for s, _ in reached])
        minutes = np.array([s / 10 / 60 + e * 3.5 / 60 for s, e in reached])
        assert row["steps_to_threshold_mean"] == pytest.approx(steps.mean())
        assert row["robot_minutes_to_threshold_mean"] == pytest.approx(minutes.mean())
        sem = 0.0 if len(steps) == 1 else np.std(steps, ddof=1) / np.sqrt(len(steps))
        assert row["steps_to_threshold_sem"] == pytest.approx(sem)
        assert [p["nauc_standard"] for p in row["per_seed"]] == pytest.approx(list(nauc))
    # K=1 at W=0.1: seeds 0 and 2 reach 0.9 (at 4000 and 3000 env steps), seed 1 never
    assert by[1, 0.1]["n_reached"] == 2 and by[1, 0.1]["steps_to_threshold_mean"] == pytest.approx(3500)
    assert by[1, 0.1]["steps_to_threshold_sem"] == pytest.approx(np.std([4000, 3000], ddof=1) / np.sqrt(2))
    assert by[1, 0.1]["per_seed"][1]["steps_to_threshold"] is None
    for W in (0.1, 0.3):
        base, k9 = by[1, W], by[9, W]
        assert base["nauc_ratio"] == 1.0 and base["nauc_ratio_lo"] is None and base["nauc_paper_ratio"] == 1.0
        assert k9["nauc_ratio"] == pytest.approx(k9["nauc_standard_mean"] / base["nauc_standard_mean"])
        assert k9["nauc_ratio_lo"] <= k9["nauc_ratio"] <= k9["nauc_ratio_hi"] and k9["nauc_ratio"] > 1.0
        assert k9["nauc_paper_ratio"] == pytest.approx(k9["nauc_paper"] / base["nauc_paper"])
    assert by[9, 0.3]["nauc_ratio"] > by[9, 0.1]["nauc_ratio"]
    assert an.summarize(runs, n_boot=2000) == rows  # deterministic
    # no K=1 row at a width -> no ratio there
    rows = an.summarize([c for c in runs if not (c.K == 1 and c.width == 0.3)], n_boot=100)
    r = an.find_row(rows, 9, 0.3)
    assert r["nauc_ratio"] is None and r["nauc_ratio_lo"] is None and r["nauc_paper_ratio"] is None


def test_summarize_budget_and_mappings() -> None:
    runs = [c.to_dict() for c in _synthetic()]  # plain dicts work as well
    rows = an.summarize(runs, budget=2500, success_at=2000, n_boot=100)
    r = an.find_row(rows, 1, 0.1)
    assert (r["span_start"], r["span_end"]) == (0.0, 2500.0)
    # seed 0 over [0, 2500] with y(2500) = 0.65 by interpolation
    area = 1000 * 0.1 + 1000 * 0.35 + 500 * (0.5 + 0.65) / 2
    assert r["per_seed"][0]["nauc_standard"] == pytest.approx(area / 2500)
    assert r["final_success_mean"] == pytest.approx(np.mean([0.5, 0.4, 0.6]))  # the last eval <= 2500
    assert r["success_at_mean"] == pytest.approx(np.mean([0.5, 0.4, 0.6]))
    assert r["n_reached"] == 0 and r["steps_to_threshold_mean"] is None and r["steps_to_threshold_sem"] is None
    one = an.summarize([runs[0]], n_boot=10)[0]
    assert one["n_seeds"] == 1 and one["nauc_standard_sem"] == 0.0 and one["nauc_ratio"] == 1.0


def test_paper_comparison() -> None:
    assert an.PAPER_PEG.speedup == pytest.approx(20.13 / 15.9)
    assert an.PAPER["cable_route"].speedup == pytest.approx(18.5 / 17.0)
    runs = [c for c in _synthetic()]
    runs = [an.RunCurve(**{**c.to_dict(), "K": 27}) if c.K == 9 else c for c in runs]
    rows = an.summarize(runs, n_boot=200)
    comp = an.paper_comparison(rows, "peg_insert")
    time_row = comp[0]
    assert time_row["paper_serl"] == 20.13 and time_row["paper_symmgrid"] == 15.9
    assert time_row["paper_ratio"] == pytest.approx(20.13 / 15.9)
    base, k27 = an.find_row(rows, 1, 0.3), an.find_row(rows, 27, 0.3)
    assert time_row["ours_K1"] == base["robot_minutes_to_threshold_mean"]
    assert time_row["ours_K27"] == k27["robot_minutes_to_threshold_mean"]
    assert time_row["ours_ratio"] == pytest.approx(time_row["ours_K1"] / time_row["ours_K27"])
    paper_form = next(r for r in comp if "paper form" in r["quantity"])
    assert paper_form["paper_ratio"] == 1.22 and paper_form["ours_ratio"] == k27["nauc_paper_ratio"]
    md = an.format_comparison(comp)
    assert md.count("\n") == len(comp) + 1 and "20.13" in md
    with pytest.raises(ValueError, match="threshold=0.932"):
        an.paper_comparison(rows, "cable_route")
    with pytest.raises(ValueError, match=r"needs rows K=1 and K=3 at W=0\.175"):
        an.paper_comparison(rows, "object_relocation")
    with pytest.raises(ValueError, match="allowed: cable_route, object_relocation, peg_insert"):
        an.paper_comparison(rows, "pcb")


def _relocation(K_of: dict[int, int] | None = None) -> list[an.RunCurve]:
    """`_synthetic`'s W=0.3 runs as a relocation grid (K 1 and 3 at W 0.175, 10,000 env steps): forward = the
    run's curve, backward = 0.8 of it, success their mean; a training curve every 500 env steps that reaches
    60% at 2000 + 1000 * seed env steps (K=1) or 1000 earlier (K=3), 25 env steps per episode."""
    runs = []
    ts = np.arange(500, 10_001, 500.0)
    for c in (c for c in _synthetic() if c.width == 0.3):
        K = (K_of or {1: 1, 9: 3})[c.K]
        fw, bw = c.success, 0.8 * c.success
        cross = 2000 + 1000 * c.seed - 1000 * (K > 1)
        runs.append(an.RunCurve(K=K, width=0.175, seed=c.seed, env_steps=c.env_steps * 2.5,
                                learner_steps=c.learner_steps, success=(fw + bw) / 2, episodes=c.episodes,
                                direction_success={"forward": fw, "backward": bw}, train_env_steps=ts,
                                train_success=np.where(ts >= cross, 0.6, 0.59), train_episodes=ts / 25))
    return runs


def test_train_steps_to_threshold() -> None:
    run = an.RunCurve(K=1, width=0.3, seed=0, env_steps=[0, 1000], learner_steps=[0, 10], success=[0.0, 0.5],
                      episodes=[0, 10], train_env_steps=[30, 60, 90, 120, 150, 180],
                      train_success=[0.0, 1.0, 0.5, 0.59, 0.6, 0.9], train_episodes=[0, 1, 2, 5, 9, 12])
    # the running mean of 1 episode counts as logged; requiring 10 episodes moves the crossing to 180
    assert an.train_steps_to_threshold(run) == 60.0
    assert an.train_steps_to_threshold(run, min_episodes=3) == 150.0
    assert an.train_steps_to_threshold(run, min_episodes=10) == 180.0
    assert an.train_steps_to_threshold(run, threshold=0.95, min_episodes=2) is None  # 1.0 came at 1 episode
    assert an.train_steps_to_threshold(run, min_episodes=3, until=149) is None
    assert an.train_steps_to_threshold(run.to_dict(), min_episodes=3, until=150) == 150.0
    assert an.TRAIN_CRITERIA["object_relocation"].threshold == 0.6  # the paper's relocation criterion
    assert set(an.TRAIN_CRITERIA) == {"object_relocation"}  # peg and cable: the eval threshold only
    with pytest.raises(ValueError, match="has no training-success curve"):
        an.train_steps_to_threshold({k: v for k, v in run.to_dict().items() if not k.startswith("train_")})


def test_run_curve_directions_and_training_round_trip() -> None:
    run = _relocation()[4]
    d = json.loads(json.dumps(run.to_dict()))
    assert set(d["direction_success"]) == {"forward", "backward"}
    back = an.RunCurve.from_mapping(d)
    assert back.directions == ("forward", "backward") and back.has_train_curve
    for name in ("success", "train_env_steps", "train_success", "train_episodes"):
        np.testing.assert_array_equal(getattr(back, name), getattr(run, name))
    np.testing.assert_array_equal(back.direction_success["backward"], run.direction_success["backward"])
    plain = _synthetic()[0]  # no optional curves: the record is the one it always was
    assert set(plain.to_dict()) == {"K", "width", "seed", "env_steps", "learner_steps", "success", "episodes"}
    assert plain.directions == () and not plain.has_train_curve


def test_summarize_directions_and_training_success() -> None:
    runs = _relocation()
    rows = an.summarize(runs, n_boot=10, train_threshold=0.6, success_at=7000)
    for row in rows:
        group = [c for c in runs if c.K == row["K"]]
        assert row["directions"] == ["forward", "backward"]
        for d in ("forward", "backward"):
            final = [c.direction_success[d][-1] for c in group]
            assert row[f"final_success_{d}_mean"] == pytest.approx(np.mean(final))
            assert row[f"final_success_{d}_sem"] == pytest.approx(np.std(final, ddof=1) / np.sqrt(3))
            at = [c.direction_success[d][c.env_steps <= 7000][-1] for c in group]  # the eval at 5000
            assert row[f"success_at_{d}_mean"] == pytest.approx(np.mean(at))
        cross = [2000 + 1000 * s - 1000 * (row["K"] > 1) for s in (0, 1, 2)]
        assert [p["train_steps_to_threshold"] for p in row["per_seed"]] == cross
        assert [p["train_episodes_at_threshold"] for p in row["per_seed"]] == [x / 25 for x in cross]
        assert row["train_steps_to_threshold_mean"] == pytest.approx(np.mean(cross))
        assert row["train_steps_to_threshold_sem"] == pytest.approx(np.std(cross, ddof=1) / np.sqrt(3))
        assert row["train_n_reached"] == 3 and row["train_threshold"] == 0.6
    # a budget cuts the training curve too: by 2500 env steps only K=1 seed 0 and K=3 seeds 0, 1 crossed
    cut = an.summarize(runs, n_boot=10, train_threshold=0.6, budget=2500)
    assert [r["train_n_reached"] for r in cut] == [1, 2]
    assert [p["train_steps_to_threshold"] for p in cut[0]["per_seed"]] == [2000.0, None, None]
    # at least 100 episodes (2500 env steps): the crossings before it move there
    late = an.summarize(runs, n_boot=10, train_threshold=0.6, train_min_episodes=100)
    assert [p["train_steps_to_threshold"] for p in late[1]["per_seed"]] == [2500.0, 2500.0, 3000.0]
    md = an.format_table(rows).splitlines()
    assert "final forward success" in md[0] and "env steps to 60% training success (reached)" in md[0]
    assert md[0].count("|") == md[2].count("|")
    # without train_threshold, rows have per-direction keys only; without directions, neither
    plain = an.summarize(runs, n_boot=10)
    assert "train_threshold" not in plain[0] and "final_success_forward_mean" in plain[0]
    assert not set(an.summarize(_synthetic(), n_boot=10)[0]) - set(an.SCALAR_COLUMNS) - {"seeds", "per_seed"}


def test_paper_comparison_relocation() -> None:
    assert an.PAPER_RELOCATION.nauc_ratio == pytest.approx(an.PAPER_RELOCATION.symmgrid_nauc
                                                           / an.PAPER_RELOCATION.serl_nauc, abs=0.005)
    runs = _relocation()
    with pytest.raises(ValueError, match="train_threshold=0.6"):
        an.paper_comparison(an.summarize(runs, n_boot=10), "object_relocation")
    eval_only = [an.RunCurve.from_mapping({k: v for k, v in c.to_dict().items() if k != "direction_success"})
                 for c in runs]
    with pytest.raises(ValueError, match="rows lack final_success_forward_mean"):
        an.paper_comparison(an.summarize(eval_only, n_boot=10, train_threshold=0.6), "object_relocation")
    rows = an.summarize(runs, n_boot=10, train_threshold=0.6)
    comp = an.paper_comparison(rows, "object_relocation")
    assert [r["quantity"].split(" (")[0] for r in comp] == [
        "forward eval success at 10000 env steps", "backward eval success at 10000 env steps",
        "env steps to 60% training success", "nAUC ratio, paper form", "nAUC ratio, standard form"]
    fwd, bwd, train, paper_form, _ = comp
    assert fwd["paper_ratio"] == pytest.approx(0.993 / 0.747) and bwd["paper_ratio"] == pytest.approx(0.953 / 0.793)
    assert fwd["ours_K1"] == pytest.approx(np.mean([c.direction_success["forward"][-1] for c in runs if c.K == 1]))
    assert bwd["ours_ratio"] == pytest.approx(bwd["ours_K3"] / bwd["ours_K1"])
    assert (train["paper_serl"], train["paper_symmgrid"]) == (10_000, 5_851)
    assert (train["ours_K1"], train["ours_K3"]) == (pytest.approx(3000.0), pytest.approx(2000.0))
    assert train["ours_ratio"] == pytest.approx(1.5)  # SERL / SymmGrid, as the paper's 10000 / 5851
    assert (paper_form["paper_serl"], paper_form["paper_symmgrid"]) == (0.191, 0.494)
    md = an.format_comparison(comp)
    assert "| 10000 | 5851 |" in md and "1e+04" not in md


def test_paper_comparison_missing_rows() -> None:
    rows = an.summarize(_synthetic(), n_boot=10)
    with pytest.raises(ValueError, match=r"needs rows K=1 and K=27 at W=0\.3"):
        an.paper_comparison(rows, "peg_insert")


def test_tables(tmp_path) -> None:
    rows = an.summarize(_synthetic(), n_boot=200)
    csv_path, json_path = an.write_table(rows, tmp_path / "t.csv", tmp_path / "sub" / "t.json", meta={"task": "x"})
    with open(csv_path) as f:
        table = list(csv.DictReader(f))
    assert len(table) == 4 and float(table[1]["nauc_ratio"]) == pytest.approx(rows[1]["nauc_ratio"])
    assert table[0]["nauc_ratio_lo"] == ""  # None on the baseline
    doc = json.loads(json_path.read_text())
    assert doc["meta"] == {"task": "x"} and doc["rows"][1]["per_seed"][0]["seed"] == 0
    assert doc["rows"][1]["nauc_ratio_hi"] == pytest.approx(rows[1]["nauc_ratio_hi"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub", "t.csv"]  # no temp files left
    assert an.jsonable({"a": [math.inf, np.float32(0.5)], "b": math.nan, "c": np.int64(2)}) == {
        "a": ["inf", 0.5], "b": None, "c": 2}
    md = an.format_table(rows)
    lines = md.splitlines()
    assert len(lines) == 2 + len(rows) and lines[0].count("|") == lines[2].count("|")
    assert "env steps to 90%" in lines[0] and "(2/3)" in lines[2]
    assert f"[{rows[1]['nauc_ratio_lo']:.3f}, {rows[1]['nauc_ratio_hi']:.3f}]" in lines[3]


@pytest.mark.parametrize(("call", "match"), [
    (lambda: an.nauc_standard([0], [0.5]), r"got 1 point\(s\); allowed: >= 2"),
    (lambda: an.nauc_paper([0, 1], [0.5]), "x has 2 points and y 1; allowed: equal lengths"),
    (lambda: an.nauc_standard([0, 1], [0.5, math.nan]), "NaN or inf at index 1"),
    (lambda: an.nauc_standard([0, 2, 1], [0.5, 0.5, 0.5]), "x decreases at index 2"),
    (lambda: an.nauc_standard([0, 1], [0.5, 1.5]), r"1.5 is outside \[0, 1\]"),
    (lambda: an.nauc_standard([0, 1], [0.5, 0.5], 0, 2), r"span \[0, 2\] is invalid"),
    (lambda: an.nauc_standard([0, 1], [0.5, 0.5], 1, 1), r"span \[1, 1\] is invalid"),
    (lambda: an.nauc_paper([-1, 0], [0.5, 0.5]), "x_end=0; allowed: x_end > 0"),
    (lambda: an.steps_to_threshold([0, 1], [0.5, 0.5], threshold=0), "threshold=0 is invalid"),
    (lambda: an.mean_sem([0.5, math.nan]), "non-finite value nan"),
    (lambda: an.curves_mean_sem([[0, 1]], [], [0.5]), "got 1 x and 0 y arrays"),
    (lambda: an.curves_mean_sem([[0, 1]], [[0.5, 1.5]], [0.5]), r"1.5 is outside \[0, 1\]"),
    (lambda: an.bootstrap_ratio_ci([], [0.5]), "non-empty 1-D"),
    (lambda: an.bootstrap_ratio_ci([0.5], [0.0, 0.0]), r"mean\(b\) = 0"),
    (lambda: an.bootstrap_ratio_ci([0.5], [0.5], level=1.0), "level=1.0 is invalid"),
    (lambda: an.bootstrap_ratio_ci([0.5], [0.5], n_boot=0), "n_boot=0 is invalid"),
    (lambda: an.robot_minutes(-1, 0), "env_steps=-1 is invalid"),
    (lambda: an.summarize([]), "no runs"),
    (lambda: an.RunCurve(K=0, width=0.3, seed=0, env_steps=[0], learner_steps=[0], success=[0], episodes=[0]),
     "K=0 is invalid"),
    (lambda: an.RunCurve(K=1, width=0.3, seed=0, env_steps=[0, 1], learner_steps=[0], success=[0, 0],
                          episodes=[0, 0]), "learner_steps has 1 points but env_steps has 2"),
    (lambda: an.RunCurve(K=1, width=-0.3, seed=0, env_steps=[0], learner_steps=[0], success=[0], episodes=[0]),
     "width=-0.3 is invalid"),
    (lambda: an.RunCurve.from_mapping({"K": 1}), "lacks width, seed"),
    (lambda: an.format_table([]), "no rows"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "direction_success": {"forward": [0.5]}}),
     r"direction_success\['forward'\] has 1 points but env_steps has 5"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "direction_success": {"Fwd": [0.0] * 5}}),
     "direction name 'Fwd' is invalid"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "direction_success": {"forward": [0, 0, 0, 0, 2.0]}}),
     r"2 is outside \[0, 1\]"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "direction_success": {}}), "direction_success={} is invalid"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "train_episodes": None}),
     "the training curve has train_env_steps, train_success only"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "train_env_steps": [30, 20] * 10}),
     "train_env_steps decreases"),
    (lambda: an.RunCurve(**{**_relocation()[0].to_dict(), "train_success": [1.2] * 20}), r"1.2 is outside \[0, 1\]"),
    (lambda: an.summarize(_synthetic()[:1] + _relocation()[:1]), "has directions"),
    (lambda: an.summarize(_synthetic(), train_threshold=0.6), "has no training-success curve"),
    (lambda: an.summarize(_relocation(), train_threshold=0.0), "train_threshold=0.0 is invalid"),
    (lambda: an.summarize(_relocation(), train_threshold=0.6, train_min_episodes=-1), "min_episodes=-1 is invalid"),
])
def test_errors(call, match) -> None:
    with pytest.raises(ValueError, match=match) as e:
        call()
    assert "\n" not in str(e.value)


def test_summarize_errors() -> None:
    runs = _synthetic()
    with pytest.raises(ValueError, match="appears twice"):
        an.summarize([runs[0], runs[0]])
    with pytest.raises(ValueError, match=r"budget=5000 is invalid; allowed: 0 < budget <= 4000"):
        an.summarize(runs, budget=5000)
    with pytest.raises(ValueError, match="success_at=-1 is invalid"):
        an.summarize(runs, success_at=-1)
    late = an.RunCurve(**{**runs[0].to_dict(), "seed": 9, "env_steps": [5000, 6000, 7000, 8000, 9000]})
    with pytest.raises(ValueError, match="share no env-step span"):
        an.summarize([runs[0], late])
