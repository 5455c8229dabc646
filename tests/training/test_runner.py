"""The training run end to end on CPU: a tiny state-only reach run beats the random and the untrained policy,
traces once, writes its run dir (metrics, TensorBoard, plot, checkpoint), resumes its counters, RNG stream and
running training success; seeds vmap; the early-exit evaluation equals a full-horizon rollout."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_testutil import NUM_SEEDS, TINY, one_transition

from symmgrid_mjx import checkpoint as ckpt
from symmgrid_mjx import policy as pol
from symmgrid_mjx.training import logs, programs, runner
from symmgrid_mjx.training.config import TrainConfig, resolve_profile

TRACED_ONCE = {"init": 1, "demos": 1, "collect": 1, "train": 1, "eval": 1}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    cfg = resolve_profile({**TINY, "run.run_dir": str(run_dir)}, "cpu")
    trainer = programs.Trainer(programs.make_setup(cfg))
    events = []
    logger = logs.RunLogger(run_dir, cfg.run.env_steps, progress=False, log=lambda *_: None)

    def progress(p):
        events.append(p.kind)
        logger(p)

    try:
        summary = runner.run(cfg, progress_fn=progress, trainer=trainer)
    finally:
        logger.close()
    return cfg, summary, run_dir, trainer, events


def _rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_tiny_reach_run_beats_random_and_untrained_policy(tiny_run):
    cfg, summary, run_dir, _, _ = tiny_run
    # Two baselines it must beat: the uniform-random actions taken before learning starts, and the untrained
    # deterministic policy (the step-0 eval), which must fail for the test to mean anything.
    rows = _rows(run_dir)
    evals = [r["eval_success"] for r in rows if "eval_success" in r]
    assert evals[0] <= 0.25, evals
    assert summary["eval_success"] >= evals[0] + 0.5, evals
    assert summary["random_policy_episodes"] >= 8
    assert summary["eval_success"] >= 0.75, summary
    assert summary["eval_success"] > summary["random_policy_success"] + 0.4, summary
    # The dense progress measure moves with it: the goal (1.5 cm radius) is 5.8 cm from every reset.
    dist = [r["eval_goal_distance"] for r in rows if "eval_goal_distance" in r]
    assert dist[0] > 0.02 and dist[-1] < 0.5 * dist[0], dist
    assert summary["eval_goal_distance"] == pytest.approx(dist[-1])


def test_each_program_traced_once_and_progress_reported(tiny_run):
    _, summary, _, _, events = tiny_run
    assert summary["trace_counts"] == TRACED_ONCE
    assert events[0] == "startup" and events.count("eval") == 4 and events.count("train") >= 2


def test_run_dir_contents(tiny_run):
    cfg, _, run_dir, _, _ = tiny_run
    saved = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    assert saved == cfg and saved.env.task == "peg_reach"
    rows = _rows(run_dir)
    evals = [r for r in rows if "eval_success" in r]
    assert [r["env_steps"] for r in evals] == [0, 320, 640, 960]
    assert all(r["robot_minutes"] == pytest.approx(r["env_steps"] / 600) for r in rows)
    steps = [r["env_steps"] for r in rows if "train_success" in r]
    assert steps == sorted(steps) and steps[-1] == cfg.run.env_steps
    assert any("critic_loss" in r for r in rows)
    header = (run_dir / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"env_steps", "eval_success", "eval_episode_len", "eval_goal_distance", "eval_goal_angle", "wall_s",
            "robot_minutes", "train_success"} <= set(header)
    assert (run_dir / "learning_curve.png").stat().st_size > 1000
    assert (run_dir / "demos.npz").is_file()
    events = list((run_dir / "tb" / "seed_1").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 100  # one writer per seed
    assert ckpt.latest_checkpoint(run_dir).name == f"ckpt_{cfg.run.env_steps:010d}"


def test_resume_continues_counters_rng_and_running_success(tiny_run, tmp_path):
    cfg, summary, run_dir, trainer, _ = tiny_run
    resumed_dir = tmp_path / "resumed"
    shutil.copytree(run_dir, resumed_dir)
    meta = ckpt.read_meta(resumed_dir)["metadata"]
    assert meta["episodes"] == summary["episodes"]
    with open(resumed_dir / "metrics.jsonl", "ab") as f:  # a torn last line (killed mid-write) must not survive
        f.write(b'{"env_steps": 99')
    more = cfg.with_overrides({"run.run_dir": str(resumed_dir), "run.env_steps": cfg.run.env_steps + 16})
    seen = {}
    original = trainer.step

    def first_call(ts, learn):
        seen.setdefault("steps", int(ts.env_steps[0]))
        return original(ts, learn)

    trainer.step = first_call
    logger = logs.RunLogger(resumed_dir, more.run.env_steps, progress=False, log=lambda *_: None)
    try:
        resumed = runner.run(more, resume=True, trainer=trainer, progress_fn=logger)
    finally:
        del trainer.step
        logger.close()
    assert seen["steps"] == cfg.run.env_steps
    assert resumed["env_steps"] == cfg.run.env_steps + 16
    rows = _rows(resumed_dir)  # every line parses: the torn one was dropped
    assert rows[-1]["env_steps"] == cfg.run.env_steps + 16
    # The episode counter continues, and the running success starts from the saved window, not from zero.
    before = [r for r in rows if "train_success" in r and r["env_steps"] <= cfg.run.env_steps][-1]
    after = [r for r in rows if "train_success" in r and r["env_steps"] > cfg.run.env_steps][0]
    new = after["episodes"] - before["episodes"]
    assert new >= 0 and before["episodes"] > 0
    # a window of n values moves by at most new/n; restarted from empty it would be the mean of `new` alone
    n = min(runner.TRAIN_WINDOW, before["episodes"])
    assert abs(after["train_success"] - before["train_success"]) <= new / n + 1e-9
    assert resumed["trace_counts"] == TRACED_ONCE  # nothing retraced


def test_a_dir_holding_a_run_is_refused(tiny_run):
    cfg, _, run_dir, _, _ = tiny_run
    before = (run_dir / "metrics.jsonl").read_bytes()
    with pytest.raises(ValueError, match="already holds a run; allowed: a new directory"):
        runner.run(cfg)
    assert (run_dir / "metrics.jsonl").read_bytes() == before  # nothing appended or overwritten


@pytest.mark.slow
def test_seeds_vmapped_together_equal_seeds_run_alone(tiny_run, multi_seed_trainer):
    """num_seeds=4 in one program gives each seed the same trajectory and parameters as running it alone."""
    from symmgrid_mjx.buffer import replay

    cfg, _, _, alone, _ = tiny_run  # compiled for one seed
    both = multi_seed_trainer
    assert both.setup.cfg.with_overrides({"run.num_seeds": 1, "run.run_dir": cfg.run.run_dir}) == cfg
    lowering = (both.setup.agent_cfg.network.conv_lowering, alone.setup.agent_cfg.network.conv_lowering)
    assert lowering == ("patches", "patches")  # on a CPU, one seed too (training.programs.conv_lowering)
    one = one_transition()

    def drive(trainer, seeds):  # `alone` reuses the run's precompiled programs (a plain jit call would recompile)
        ts = trainer.initial_state(seeds)
        ts = ts.replace(demo=jax.vmap(lambda d: replay.insert(trainer.setup.demo_spec, d, one))(ts.demo))
        ts, _ = trainer.step(ts, False)
        ts, _ = trainer.step(ts, True)
        return ts

    together = drive(both, list(range(NUM_SEEDS)))
    n = cfg.run.num_worlds  # env worlds are one flat, seed-major batch
    for i in range(NUM_SEEDS):
        solo = drive(alone, [i])
        np.testing.assert_allclose(together.env.obs["state"][i * n:(i + 1) * n], solo.env.obs["state"], atol=1e-4)
        for a, b in zip(jax.tree.leaves(together.agent.critic), jax.tree.leaves(solo.agent.critic), strict=True):
            np.testing.assert_allclose(a[i], b[0], atol=5e-4, rtol=1e-3)  # batched vs single GEMM rounding
    assert not np.allclose(together.env.obs["state"][:n], together.env.obs["state"][n:2 * n])


def _full_horizon_eval(setup, agents, keys):
    """Reference: every world stepped for the whole horizon under lax.scan (no early exit)."""
    s, n, horizon = keys.shape[0], setup.eval_worlds, setup.env.params.max_episode_steps
    env = setup.eval_batched
    ks = jax.vmap(lambda k: jax.random.split(k, horizon + 1))(keys)
    st = env.reset_worlds(programs.world_keys(setup, ks[:, 0], n))

    def body(carry, k):
        st, finished, succ, length, dist, angle = carry
        a = jax.vmap(lambda ag, o: pol.policy_apply(ag, o, deterministic=True))(agents, programs.by_seed(st.obs, s))
        st = env.step_worlds(st, programs.flat_worlds(a), programs.world_keys(setup, k, n))
        ends = (st.done > 0) & ~finished
        succ = jnp.where(ends, st.metrics["success"], succ)
        dist = jnp.where(ends, st.metrics["goal_distance"], dist)
        angle = jnp.where(ends, st.metrics["goal_angle"], angle)
        length = jnp.where(finished, length, length + 1)
        return (st, finished | ends, succ, length, dist, angle), None

    z = jnp.zeros(s * n, jnp.float32)
    init = (st, jnp.zeros(s * n, bool), z, jnp.zeros(s * n, jnp.int32), z, z)
    (_, _, succ, length, dist, angle), _ = jax.lax.scan(body, init, jnp.moveaxis(ks[:, 1:], 1, 0))
    return {"success": succ, "episode_len": length, "goal_distance": dist, "goal_angle": angle}


def _trained_agents(trainer, run_dir):
    ts = trainer.initial_state()
    target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
    return ckpt.restore_checkpoint(run_dir, target)[0]["agent"]


@pytest.mark.parametrize("platform, rows, lowering", [("cpu", 1, "patches"), ("cpu", 4, "patches"),
                                                      ("gpu", 1, "xla"), ("gpu", 2, "patches")])
def test_conv_lowering_is_patches_on_a_cpu_and_for_vmapped_rows(platform, rows, lowering):
    assert programs.conv_lowering(platform, rows) == lowering


def test_early_exit_eval_equals_a_full_horizon_rollout(tiny_run):
    _, _, run_dir, trainer, _ = tiny_run
    agents = _trained_agents(trainer, run_dir)
    keys = jax.random.split(jax.random.PRNGKey(3), 1)
    stats, _ = trainer.eval_call(agents, keys)
    ref = jax.jit(lambda a, k: _full_horizon_eval(trainer.setup, a, k))(agents, keys)
    assert set(stats) == set(ref) and all(v.shape == (1, trainer.setup.eval_worlds) for v in stats.values())
    for k in ("success", "episode_len"):
        np.testing.assert_array_equal(np.asarray(stats[k]).ravel(), np.asarray(ref[k]))
    for k in ("goal_distance", "goal_angle"):
        np.testing.assert_allclose(np.asarray(stats[k]).ravel(), np.asarray(ref[k]), atol=1e-6)
    succ, length, dist = stats["success"] > 0, stats["episode_len"], stats["goal_distance"]
    assert np.all(np.asarray(stats["goal_angle"]) == 0)  # the reach task's success has no angle condition
    np.testing.assert_array_equal(np.asarray(succ), np.asarray(dist) < 0.015)  # success <=> within its 1.5 cm
    horizon = trainer.setup.env.params.max_episode_steps
    assert np.asarray(succ).mean() >= 0.5 and np.asarray(length).max() < horizon  # all ended early: loop exited


@pytest.mark.slow
def test_eval_env_runs_all_episodes_in_one_round(tiny_run):
    cfg, _, run_dir, trainer, _ = tiny_run
    assert trainer.setup.eval_worlds == cfg.run.num_worlds and trainer.setup.eval_batched is trainer.setup.batched
    count = lambda **kw: programs.eval_world_count(cfg.with_overrides({f"run.{k}": v for k, v in kw.items()}))  # noqa: E731
    assert count(eval_episodes=5000) == 256 and count(eval_episodes=3) == cfg.run.num_worlds
    assert count(eval_episodes=5000, num_worlds=300) == 300 and count(eval_episodes=50, num_worlds=32) == 50
    wide = programs.Trainer(programs.make_setup(cfg.with_overrides({"run.eval_episodes": 12})))
    assert wide.setup.eval_worlds == 12 and wide.setup.batched.env.num_worlds == cfg.run.num_worlds
    agents = _trained_agents(trainer, run_dir)
    calls = []
    compiled = wide.evaluate
    wide.evaluate = lambda *a: calls.append(1) or compiled(*a)
    ev, _ = runner.evaluate(wide, agents, jax.random.PRNGKey(4), episodes=12)
    succ, dist = ev["success"], ev["goal_distance"]
    assert set(ev) == {"success", "episode_len", "goal_distance", "goal_angle"}
    assert dist.shape == (1,) and 0 < dist[0] < 0.2
    assert len(calls) == 1 and succ.shape == (1,) and 0.5 <= succ[0] <= 1.0  # 12 episodes, one round
    assert np.isclose(succ[0] * 12, round(succ[0] * 12))  # a rate over exactly 12 episodes


def test_masks_are_serl_by_default_and_bootstrap_timeouts_on_request(tiny_run):
    """SERL stores 1 - done (time-limit ends included) online and for the demos; bootstrap_timeouts 1 - terminated."""
    cfg, _, _, trainer, _ = tiny_run
    assert cfg.run.masks == "serl"
    ts = trainer.initial_state()
    steps_per_call = cfg.run.iters_per_call * cfg.run.steps_per_update
    for _ in range(-(-2 * cfg.env.params.max_episode_steps // steps_per_call)):  # two episodes' worth per world
        ts, _ = trainer.collect(ts)
    on = jax.tree.map(np.asarray, jax.tree.map(lambda x: x[0], ts.online))
    valid = on.valid
    assert on.dones[valid].any()  # some episodes ended (by the 30-step time limit or the goal)
    np.testing.assert_array_equal(on.masks[valid], 1.0 - on.dones[valid])
    ep = {**one_transition(), "dones": jnp.ones(1, bool), "masks": jnp.ones(1)}  # a time-limit end: file mask 1
    demo = trainer.insert_demos(trainer.initial_state().demo, [ep])
    assert float(np.asarray(demo.masks)[np.asarray(demo.valid)][0]) == 0.0
    with pytest.raises(ValueError, match="masks='done' is invalid; allowed: serl, bootstrap_timeouts"):
        cfg.with_overrides({"run.masks": "done"})
