"""Scripted demos: collected from the batched env, saved atomically in the versioned format, loaded back
in exactly the layout the replay buffer consumes."""

import jax
import numpy as np
import pytest

from symmgrid_mjx.buffer import ReplaySpec, init, insert_episodes, size
from symmgrid_mjx.envs import demos as dm
from symmgrid_mjx.symmetry import SymmetryConfig, TransitionLayout


@pytest.fixture(scope="module")
def rollout(peg_batched):
    return jax.jit(lambda k: dm.expert_rollout(peg_batched, k, record=3))  # 3 of the 4 worlds recorded


@pytest.fixture(scope="module")
def collected(peg_batched, rollout):
    eps, stats = dm.collect_demos(peg_batched.env.config, 3, seed=0, rollout=rollout, progress=False)
    return eps, stats


@pytest.mark.slow
def test_expert_rollout_is_the_env_stepped_by_hand(peg_batched, rollout):
    """The on-device rollout records exactly what stepping the batched env with the expert gives: frame
    t + 1 is the observation after action t, from the same keys (no off-by-one in the buffers), for the
    first `record` worlds."""
    from symmgrid_mjx.envs import get_task

    key, n, m = jax.random.PRNGKey(5), peg_batched.num_worlds, 3
    r = jax.device_get(rollout(key))
    assert r["obs"]["wrist_1"].shape[1] == r["actions"].shape[1] == r["ends"].shape[0] == m
    k0, k_steps = jax.random.split(key)
    step_keys = jax.random.split(k_steps, (get_task("peg_insert").params.max_episode_steps, 2))
    expert = jax.jit(jax.vmap(lambda info, k: get_task("peg_insert").expert(info, k, 0.05)))
    s = peg_batched.reset(k0)
    np.testing.assert_array_equal(r["obs"]["wrist_1"][0], np.asarray(s.obs["wrist_1"])[:m])
    for t in range(3):
        a = expert(s.info, jax.random.split(step_keys[t, 0], n))
        np.testing.assert_allclose(r["actions"][t], np.asarray(a)[:m], atol=1e-5)
        s = peg_batched.step(s, a, step_keys[t, 1])
        np.testing.assert_allclose(r["obs"]["state"][t + 1], np.asarray(s.obs["state"])[:m], atol=1e-4)
        diff = np.abs(r["obs"]["wrist_2"][t + 1].astype(int) - np.asarray(s.obs["wrist_2"])[:m].astype(int))
        assert diff.mean() < 0.5, diff.mean()
    assert not np.array_equal(r["obs"]["wrist_2"][1], r["obs"]["wrist_2"][3])  # the frames do move
    ends = r["ends"]
    assert np.all(r["dones"][ends, np.arange(m)]) and not np.any(r["dones"][np.arange(100)[:, None] < ends])


def test_demos_are_successful_consistent_episodes(collected):
    eps, stats = collected
    assert len(eps) == 3 and stats["successes"] >= 3 and stats["attempts"] == 3 * stats["rounds"]
    for ep in eps:
        t = len(ep["actions"])
        assert ep["observations"]["state"].shape == (t, 19) and ep["observations"]["wrist_1"].shape == (t, 32, 32, 3)
        assert ep["observations"]["wrist_1"].dtype == np.uint8 and ep["actions"].shape == (t, 6)
        assert ep["rewards"][-1] == 1.0 and ep["dones"][-1] and ep["masks"][-1] == 0.0
        assert not ep["dones"][:-1].any() and np.all(ep["masks"][:-1] == 1.0)
        # Pointer consistency: each next obs is the following step's obs.
        np.testing.assert_array_equal(ep["next_observations"]["wrist_2"][:-1], ep["observations"]["wrist_2"][1:])
        np.testing.assert_allclose(ep["observations"]["state"][0, 4:10], 0.0, atol=1e-4)  # relative frame origin


def test_save_load_round_trip_and_buffer_layout(collected, tmp_path):
    eps, _ = collected
    path = dm.save_demos(tmp_path / "d.npz", eps, {"task": "peg_insert"})
    loaded, meta = dm.load_demos(path)
    assert meta["format"] == dm.FORMAT and meta["version"] == dm.VERSION and meta["cameras"] == ["wrist_1", "wrist_2"]
    for a, b in zip(eps, loaded, strict=True):
        for k in ("actions", "rewards", "masks", "dones", "reset_pose"):
            np.testing.assert_array_equal(a[k], b[k])
        for part in ("observations", "next_observations"):
            for k in a[part]:
                np.testing.assert_array_equal(a[part][k], b[part][k])
    shapes = {"wrist_1": (32, 32, 3), "wrist_2": (32, 32, 3)}
    spec = ReplaySpec.create(TransitionLayout.create(ego_keys=("wrist_1", "wrist_2"), exo={}),
                             SymmetryConfig(K=3, width=0.1), 1, 500, shapes, 6)
    st = insert_episodes(spec, init(spec), loaded)
    assert int(size(spec, st)) == sum(len(e["actions"]) for e in eps)


def test_killed_write_leaves_no_file_and_bad_files_are_refused(collected, tmp_path, monkeypatch):
    eps, _ = collected
    target = tmp_path / "demos.npz"

    def boom(*a, **k):
        raise KeyboardInterrupt  # a kill in the middle of writing

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(KeyboardInterrupt):
        dm.save_demos(target, eps, {})
    monkeypatch.undo()
    assert not target.exists() and not list(tmp_path.iterdir())  # no half file, no temp left behind
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a symmgrid_mjx demo file"):
        dm.load_demos(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError, match="not found"):
        dm.load_demos(tmp_path / "missing.npz")


def test_the_round_limit_scales_with_the_episodes_needed(peg_batched, rollout):
    """Few worlds per round still collect many demos (61 from 3 recorded worlds needs over 20 rounds); an expert
    that never succeeds stops after enough rounds for 4x the episodes needed, with a one-line error."""
    r = jax.device_get(rollout(jax.random.PRNGKey(1)))
    ok = int(np.asarray(r["success"])[np.asarray(r["ends"]), np.arange(3)].sum())
    assert ok >= 1
    eps, stats = dm.collect_demos(peg_batched.env.config, 61, rollout=lambda k: r, progress=False)
    assert len(eps) == 61 and stats["rounds"] == -(-61 // ok) > 20
    never = {**r, "success": np.zeros_like(r["success"])}
    with pytest.raises(RuntimeError, match=r"0 of 61 successful demos in 82 rounds of 3 episodes"):
        dm.collect_demos(peg_batched.env.config, 61, rollout=lambda k: never, progress=False)
