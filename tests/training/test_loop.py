"""The training loop end to end on CPU: a tiny state-only reach run beats the random and the untrained
policy, traces once, writes its run dir, resumes its counters and RNG stream; train_iter vmaps over seeds;
CLI errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_testutil import NUM_SEEDS, TINY, one_transition

from symmgrid_mjx import cli
from symmgrid_mjx.training import checkpoint as ckpt
from symmgrid_mjx.training import loop
from symmgrid_mjx.training.config import TrainConfig, resolve_profile


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    cfg = resolve_profile(dict(TINY, run_dir=str(run_dir)), "cpu")
    trainer = loop.Trainer(loop.make_setup(cfg))
    summary = loop.run(cfg, progress=False, log=lambda *_: None, trainer=trainer)
    return cfg, summary, run_dir, trainer


def test_tiny_reach_run_beats_random_and_untrained_policy(tiny_run):
    cfg, summary, run_dir, _ = tiny_run
    # Two baselines it must beat: the uniform-random actions the loop takes before learning starts, and
    # the untrained deterministic policy (the step-0 eval), which must fail for the test to mean anything.
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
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


def test_each_jitted_function_traced_once(tiny_run):
    _, summary, _, _ = tiny_run
    assert summary["trace_counts"] == {"init": 1, "demos": 1, "collect": 1, "train": 1, "eval": 1}


def test_run_dir_contents(tiny_run):
    cfg, _, run_dir, _ = tiny_run
    assert json.loads((run_dir / "config.json").read_text())["task"] == "peg_reach"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval_success" in r]
    assert [r["env_steps"] for r in evals] == [0, 320, 640]
    assert all(r["robot_minutes"] == pytest.approx(r["env_steps"] / 600) for r in rows)
    steps = [r["env_steps"] for r in rows if "train_success" in r]
    assert steps == sorted(steps) and steps[-1] == cfg.env_steps
    assert any("critic_loss" in r for r in rows)
    header = (run_dir / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"env_steps", "eval_success", "eval_episode_len", "eval_goal_distance", "eval_goal_angle", "wall_s",
            "robot_minutes", "train_success"} <= set(header)
    assert (run_dir / "learning_curve.png").stat().st_size > 1000
    assert (run_dir / "demos.npz").is_file()
    assert ckpt.latest_checkpoint(run_dir).name == f"ckpt_{cfg.env_steps:010d}"


def test_resume_continues_counters_and_rng_without_recompiling(tiny_run, tmp_path):
    import shutil

    cfg, _, run_dir, trainer = tiny_run
    resumed_dir = tmp_path / "resumed"
    shutil.copytree(run_dir, resumed_dir)
    meta = ckpt.read_meta(resumed_dir)
    saved_rng = np.asarray(meta["metadata"]["rng"], np.uint32)
    # A torn last line (killed mid-write) must not survive the reopen.
    with open(resumed_dir / "metrics.jsonl", "ab") as f:
        f.write(b'{"env_steps": 99')
    more = TrainConfig.from_dict({**cfg.to_dict(), "run_dir": str(resumed_dir), "env_steps": cfg.env_steps + 16})
    seen = {}
    original = trainer.step

    def first_call(ts, learn):
        seen.setdefault("rng", np.asarray(ts.rng))
        seen.setdefault("steps", int(ts.env_steps[0]))
        return original(ts, learn)

    trainer.step = first_call
    try:
        summary = loop.run(more, resume=True, progress=False, log=lambda *_: None, trainer=trainer)
    finally:
        del trainer.step
    assert seen["steps"] == meta["step"] == cfg.env_steps
    np.testing.assert_array_equal(seen["rng"], saved_rng)
    assert summary["env_steps"] == cfg.env_steps + 16
    rows = [json.loads(line) for line in (resumed_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["env_steps"] == cfg.env_steps + 16  # every line parses: the torn one was dropped
    assert summary["trace_counts"] == {"init": 1, "demos": 1, "collect": 1, "train": 1, "eval": 1}  # nothing retraced


def test_seeds_vmapped_together_equal_seeds_run_alone(tiny_run, multi_seed_trainer):
    """num_seeds=4 in one program gives each seed the same trajectory and parameters as running it alone."""
    from symmgrid_mjx.buffer import replay

    cfg, _, _, alone = tiny_run  # compiled for one seed
    both = multi_seed_trainer  # the tiny config with NUM_SEEDS seeds (shared with test_sharding)
    assert {**both.setup.cfg.to_dict(), "num_seeds": 1, "run_dir": cfg.run_dir} == cfg.to_dict()
    one = one_transition()

    def drive(trainer, seeds):  # `alone` reuses the run's precompiled programs (a plain jit call would recompile)
        ts = trainer.initial_state(seeds)
        demo = jax.vmap(lambda d: replay.insert(trainer.setup.demo_spec, d, one))(ts.demo)
        ts = ts.replace(demo=demo)
        ts, _ = trainer.step(ts, False)
        ts, _ = trainer.step(ts, True)
        return ts

    together = drive(both, list(range(NUM_SEEDS)))
    n = cfg.num_worlds  # env worlds are one flat, seed-major batch
    for i in range(NUM_SEEDS):
        solo = drive(alone, [i])
        np.testing.assert_allclose(together.env.obs["state"][i * n:(i + 1) * n], solo.env.obs["state"], atol=1e-4)
        for a, b in zip(jax.tree.leaves(together.agent.critic), jax.tree.leaves(solo.agent.critic), strict=True):
            np.testing.assert_allclose(a[i], b[0], atol=2e-4, rtol=1e-3)
    assert not np.allclose(together.env.obs["state"][:n], together.env.obs["state"][n:2 * n])


def _full_horizon_eval(setup, agents, keys):
    """Reference: every world stepped for the whole horizon under lax.scan (no early exit)."""
    from symmgrid_mjx import policy as pol

    s, n, horizon = keys.shape[0], setup.eval_worlds, setup.env.params.max_episode_steps
    env = setup.eval_batched
    ks = jax.vmap(lambda k: jax.random.split(k, horizon + 1))(keys)
    st = env.reset_worlds(loop._world_keys(setup, ks[:, 0], n))

    def body(carry, k):
        st, finished, succ, length, dist, angle = carry
        a = jax.vmap(lambda ag, o: pol.policy_apply(ag, o, deterministic=True))(agents, loop._by_seed(st.obs, s))
        st = env.step_worlds(st, loop._flat(a), loop._world_keys(setup, k, n))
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


def test_early_exit_eval_equals_a_full_horizon_rollout(tiny_run):
    cfg, _, run_dir, trainer = tiny_run
    ts = trainer.initial_state()
    target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
    agents = ckpt.restore_checkpoint(run_dir, target)[0]["agent"]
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
    # success <=> ended within the reach task's 1.5 cm radius (its goal_distance is its success test)
    np.testing.assert_array_equal(np.asarray(succ), np.asarray(dist) < 0.015)
    horizon = trainer.setup.env.params.max_episode_steps
    assert np.asarray(succ).mean() >= 0.5 and np.asarray(length).max() < horizon  # all ended early: loop exited


def test_eval_env_runs_all_episodes_in_one_round(tiny_run):
    cfg, _, run_dir, trainer = tiny_run
    assert trainer.setup.eval_worlds == cfg.num_worlds and trainer.setup.eval_batched is trainer.setup.batched
    count = lambda **kw: loop.eval_world_count(TrainConfig.from_dict({**cfg.to_dict(), **kw}))  # noqa: E731
    assert count(eval_episodes=5000) == 256 and count(eval_episodes=3) == cfg.num_worlds
    assert count(eval_episodes=5000, num_worlds=300) == 300 and count(eval_episodes=50, num_worlds=32) == 50
    wide = loop.Trainer(loop.make_setup(TrainConfig.from_dict({**cfg.to_dict(), "eval_episodes": 12})))
    assert wide.setup.eval_worlds == 12 and wide.setup.batched.env.num_worlds == cfg.num_worlds
    ts = trainer.initial_state()
    target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
    agents = ckpt.restore_checkpoint(run_dir, target)[0]["agent"]
    calls = []
    compiled = wide.evaluate
    wide.evaluate = lambda *a: calls.append(1) or compiled(*a)
    ev, _ = loop.evaluate(wide, agents, jax.random.PRNGKey(4), episodes=12)
    succ, dist = ev["success"], ev["goal_distance"]
    assert set(ev) == {"success", "episode_len", "goal_distance", "goal_angle"}
    assert dist.shape == (1,) and 0 < dist[0] < 0.2
    assert len(calls) == 1 and succ.shape == (1,) and 0.5 <= succ[0] <= 1.0  # 12 episodes, one round
    assert np.isclose(succ[0] * 12, round(succ[0] * 12))  # a rate over exactly 12 episodes
    st_wide, _ = compiled(agents, jax.random.split(jax.random.PRNGKey(3), 1))
    s_wide, l_wide = st_wide["success"], st_wide["episode_len"]
    horizon = wide.setup.env.params.max_episode_steps
    assert s_wide.shape == l_wide.shape == (1, 12) and 0 < int(l_wide.min()) <= int(l_wide.max()) <= horizon
    # (equality with a full-horizon rollout is checked for the training-sized env above; same code path)


@pytest.mark.parametrize("argv, needle", [
    (["train", "--K", "0"], "K=0 is invalid"),
    (["train", "--width", "-0.1"], "width=-0.1 is invalid"),
    (["train", "--task", "pegg"], "unknown task 'pegg'"),
    (["train", "--resume", "/nonexistent/run"], "is not a run directory"),
    (["train", "--conv-lowering", "fft"], "invalid choice: 'fft'"),
])
def test_cli_errors_exit_2_with_one_line(argv, needle, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_new_run_refuses_a_dir_holding_a_run(tiny_run, tmp_path, monkeypatch, capsys):
    cfg, _, run_dir, _ = tiny_run
    before = (run_dir / "metrics.jsonl").read_bytes()
    with pytest.raises(ValueError, match="already holds a run; allowed: a new directory"):
        loop.run(cfg, progress=False, log=lambda *_: None)
    assert (run_dir / "metrics.jsonl").read_bytes() == before  # nothing appended or overwritten
    assert cli.main(["train", "--task", "peg_reach", "--state-only", "--run-dir", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert "already holds a run" in err and "\n" not in err
    # Without --run-dir the default name moves on to a free one instead.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs/peg_insert_K27_W0.3_s0").mkdir(parents=True)
    (tmp_path / "runs/peg_insert_K27_W0.3_s0_2").mkdir()
    assert loop._fresh_dir("runs/peg_insert_K27_W0.3_s0") == "runs/peg_insert_K27_W0.3_s0_3"
    assert loop._fresh_dir("runs/other") == "runs/other"


def test_profiles_pick_a_conv_lowering_the_agent_knows():
    from symmgrid_mjx.agents import networks as nets
    from symmgrid_mjx.agents import rlpd
    from symmgrid_mjx.envs import base as envs_base
    from symmgrid_mjx.training import config as tc

    assert set(tc.CONV_LOWERINGS) == set(nets.CONV_LOWERINGS)
    assert set(tc.CONV_TRUNKS) == set(nets.CONV_TRUNKS)
    assert (tc.OPTIMIZER_LAYOUTS, tc.ACTOR_EMBEDDINGS, tc.TARGET_BATCHINGS) == (
        rlpd.OPTIMIZER_LAYOUTS, rlpd.ACTOR_EMBEDDINGS, rlpd.TARGET_BATCHINGS)
    assert tc.GRAPH_MODES == envs_base.GRAPH_MODES
    from symmgrid_mjx.agents import AgentConfig

    for name, fields in nets.CONV_TRUNKS.items():  # every named trunk is a valid agent config
        assert AgentConfig(**fields).network.conv_strides == fields.get("conv_strides", (2, 2, 2, 2)), name
    with pytest.raises(ValueError, match="conv_trunk='patch8' is invalid; allowed: default, patch4"):
        resolve_profile({"conv_trunk": "patch8"}, "gpu")
    with pytest.raises(ValueError, match="graph_mode='cuda' is invalid; allowed: auto, warp, warp_staged"):
        resolve_profile({"graph_mode": "cuda"}, "gpu")
    with pytest.raises(ValueError, match="actor_embedding='stale' is invalid; allowed: fresh, reuse"):
        resolve_profile({"actor_embedding": "stale"}, "gpu")
    with pytest.raises(ValueError, match="impl='jax' is invalid; allowed: warp, c"):
        resolve_profile({"impl": "jax"}, "cpu")
    assert set(tc.IMPLS) <= set(envs_base.IMPLS)
    assert resolve_profile({}, "cpu").impl == "c" and resolve_profile({}, "gpu").impl == "warp"
    assert resolve_profile({"impl": "warp"}, "cpu").impl == "warp"
    assert resolve_profile({}, "gpu").conv_trunk == "patch4" and resolve_profile({}, "cpu").conv_trunk == "default"
    for platform in ("cpu", "gpu"):  # auto: lax.conv for one agent, patch matmuls for vmapped seeds
        assert resolve_profile({}, platform).conv_lowering == "xla"
        assert resolve_profile({"num_seeds": 3}, platform).conv_lowering == "patches"
    assert resolve_profile({"num_seeds": 3, "conv_lowering": "xla"}, "gpu").conv_lowering == "xla"
    assert resolve_profile({"conv_lowering": "stem_patches"}, "cpu").conv_lowering == "stem_patches"
    with pytest.raises(ValueError, match="conv_lowering='fft' is invalid"):
        TrainConfig(conv_lowering="fft")


def test_compile_cache_choice(tmp_path, monkeypatch):
    import jax

    calls = {}
    monkeypatch.setattr(jax.config, "update", lambda k, v: calls.__setitem__(k, v))
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert cli._compile_cache("off") is None and not calls
    target = tmp_path / "cache"
    assert cli._compile_cache(str(target)) == str(target) and target.is_dir()
    assert calls["jax_compilation_cache_dir"] == str(target)
    assert calls["jax_compilation_cache_max_size"] == 2 * 1024**3  # filelock is a dependency: the cap holds
    calls.clear()
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cli._compile_cache("auto") == str(tmp_path / ".cache/symmgrid_mjx/jax")  # this suite runs on CPU
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/elsewhere")
    calls.clear()
    assert cli._compile_cache(str(target)) == "/elsewhere" and not calls  # the user's setting wins


def test_compile_cache_drops_entries_without_atime(tmp_path):
    (tmp_path / "jit_a-1-cache").write_bytes(b"x")
    (tmp_path / "jit_a-1-atime").write_bytes(b"t")
    (tmp_path / "jit_b-2-cache").write_bytes(b"y")  # its -atime was never written (killed run)
    assert cli._drop_orphan_cache_entries(str(tmp_path)) == ["jit_b-2-cache"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jit_a-1-atime", "jit_a-1-cache"]


def test_graph_mode_reaches_the_training_and_eval_envs(tmp_path):
    import warp as wp

    setup = loop.make_setup(resolve_profile(dict(TINY, graph_mode="none", eval_episodes=16,
                                                 run_dir=str(tmp_path)), "cpu"))
    assert setup.eval_batched.env is not setup.env  # 16 eval episodes > 8 training worlds: its own env
    for env in (setup.env, setup.eval_batched.env):
        assert env.config.graph_mode == "none" and env.backend == "mujoco-c"  # the CPU profile's impl
        assert env.mx.opt._impl.graph_mode == wp.JaxCallableGraphMode.NONE
