"""StudyConfig: validation, the runs it trains (K = 1 once per seed) and their split into equal programs."""

import pytest

from symmgrid_mjx.study import REGIMES, StudyConfig, train_config


def test_runs_cover_the_grid_with_k1_once_per_seed():
    s = StudyConfig(K=(1, 3), width=(0.1, 0.3), seeds=2, seed=5)
    assert s.runs() == [(1, 0.1, 5), (3, 0.1, 5), (3, 0.3, 5), (1, 0.1, 6), (3, 0.1, 6), (3, 0.3, 6)]
    full = StudyConfig()  # 4 K x 3 W x 5 seeds: K = 1 is trained once per seed, not once per width
    assert len(full.runs()) == 5 * (1 + 3 * 3)


@pytest.mark.parametrize("parallel", [0, 1, 3, 4, 5, 6])
def test_programs_are_equal_sized_and_hold_every_run_once(parallel):
    s = StudyConfig(K=(1, 3), width=(0.1, 0.3), seeds=2, parallel_runs=parallel)
    progs = s.programs()
    assert len({len(p) for p in progs}) == 1  # one shape: one compile
    assert len(progs[0]) <= (parallel or len(s.runs()))
    real = [r for i, p in enumerate(progs) for r in p[: s.real_runs(i)]]
    assert real == s.runs()
    assert all(r in s.runs() for p in progs for r in p)  # padding repeats real runs


@pytest.mark.parametrize("kw, match", [
    ({"K": ()}, "--K is empty"),
    ({"K": (0, 3)}, "--K value 0 is invalid"),
    ({"width": ()}, "--width is empty"),
    ({"width": (0.0,)}, "--width value 0.0 is invalid"),
    ({"width": (-0.1,)}, "--width value -0.1 is invalid"),
    ({"seeds": 0}, "--seeds=0 is invalid"),
    ({"regime": "fast"}, "--regime='fast' is invalid; allowed: robot, throughput"),
    ({"K": (3, 3)}, "repeat a value"),
])
def test_bad_study_values_are_one_line_errors(kw, match):
    with pytest.raises(ValueError, match=match) as e:
        StudyConfig(**kw)
    assert "\n" not in str(e.value)


def test_robot_regime_matches_the_authors_learner():
    cfg = train_config(StudyConfig(K=(1, 27)), {}, "gpu")
    r = cfg.run
    assert (r.num_worlds, cfg.env.image_size, r.batch_size) == (1, 128, 256)
    assert cfg.agent.critic_actor_ratio == 8
    # 3,501 learner steps x 8 critic updates over 15,000 env steps (25 min at 10 Hz): 1.87 per transition
    assert r.updates_per_iter / r.steps_per_update == pytest.approx(3501 * 8 / 15000, rel=0.01)
    assert r.updates_per_iter % cfg.agent.critic_actor_ratio == 0
    learner_steps_per_env_step = r.updates_per_iter / cfg.agent.critic_actor_ratio / r.steps_per_update
    assert r.eval_every * learner_steps_per_env_step == pytest.approx(500, abs=0.5)  # eval every 500 learner steps
    assert (r.online_capacity, r.capacity_unit) == (3_600_000, "virtual")
    assert cfg.symmetry.K == 27  # the grid's largest K bounds the program's K


def test_user_flags_override_the_regime_but_not_the_grid():
    cfg = train_config(StudyConfig(K=(1, 3)), {"run.batch_size": 64, "run.capacity_unit": "real"}, "cpu")
    assert cfg.run.batch_size == 64 and cfg.run.capacity_unit == "real"
    assert cfg.run.num_worlds == REGIMES["robot"]["run.num_worlds"]
    with pytest.raises(ValueError, match="symmetry.K is invalid in a study"):
        train_config(StudyConfig(), {"symmetry.K": 9}, "cpu")


def test_round_trip():
    s = StudyConfig(K=(1, 9), width=(0.2,), seeds=3, regime="throughput", parallel_runs=2)
    assert StudyConfig.from_dict(s.to_dict()) == s
