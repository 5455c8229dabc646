"""Checkpoints: round trip of an agent + RNG + counters, atomic layout, keep-last-N, latest, errors."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx import checkpoint as ckpt
from symmgrid_mjx.agents import AgentConfig, NetworkConfig, RLPDAgent

# A proprio-only agent keeps this module's compile cost small; the pytree kinds are the same.
CFG = AgentConfig(network=NetworkConfig(image_keys=(), hidden_dims=(8,), proprio_latent_dim=4, action_dim=2),
                  num_critics=3)


def _state(seed: int) -> dict:
    agent = RLPDAgent.create(CFG, {"state": jnp.zeros((1, 19))}, jax.random.PRNGKey(seed))
    agent = agent.replace(step=jnp.asarray(7 + seed, jnp.int32))
    return {"agent": agent, "rng": jax.random.PRNGKey(100 + seed), "env_steps": np.int64(1234 + seed),
            "episodes": jnp.asarray(9, jnp.int32), "wall_s": np.float64(1.5)}


def _assert_trees_equal(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_equality_and_meta(tmp_path: Path) -> None:
    saved = _state(0)
    spec = {"format": 1, "task": "peg_insert", "action_dim": 2, "observations": {}}
    path = ckpt.save_checkpoint(tmp_path, 50, saved, spec=spec, metadata={"note": "x"})
    assert path.name == "ckpt_0000000050" and path.parent.name == "checkpoints"
    assert (path / "state").is_dir() and (path / "policy").is_dir()
    target = _state(1)  # same structure, different values
    restored, meta = ckpt.restore_checkpoint(tmp_path, target)
    _assert_trees_equal(restored, saved)
    assert isinstance(restored["agent"], RLPDAgent) and restored["agent"].config == CFG
    assert meta["step"] == 50 and meta["policy_spec"] == spec and meta["metadata"] == {"note": "x"}
    assert meta["network_config"]["image_keys"] == []
    # the RNG stream continues identically after a restore
    np.testing.assert_array_equal(jax.random.split(restored["rng"]), jax.random.split(saved["rng"]))
    trees, net_cfg, spec2 = ckpt.restore_policy(path)
    _assert_trees_equal(trees["actor"], jax.device_get(saved["agent"].actor))
    assert isinstance(jax.tree.leaves(trees["actor"])[0], np.ndarray) and spec2 == spec


def test_keep_last_n_latest_and_stale_tmp_cleanup(tmp_path: Path) -> None:
    state = {"x": np.arange(3, dtype=np.float32), "step": np.int32(0)}
    root = tmp_path / "checkpoints"
    root.mkdir()
    (root / ".tmp_ckpt_0000000099_dead").mkdir()  # a killed save
    assert ckpt.latest_checkpoint(tmp_path) is None
    for step in (1, 2, 3, 4, 5):
        ckpt.save_checkpoint(tmp_path, step, {**state, "step": np.int32(step)}, keep=2)
    names = sorted(p.name for p in root.iterdir())
    assert names == ["ckpt_0000000004", "ckpt_0000000005"]  # no tmp left, oldest pruned
    assert ckpt.latest_checkpoint(tmp_path).name == "ckpt_0000000005"
    restored, meta = ckpt.restore_checkpoint(root, state)  # the checkpoints/ dir resolves too
    assert int(restored["step"]) == 5 and meta["step"] == 5 and meta["network_config"] is None
    with pytest.raises(ValueError, match="no policy"):
        ckpt.restore_policy(tmp_path)
    assert json.loads((root / "ckpt_0000000005" / "meta.json").read_text())["step"] == 5


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        ckpt.restore_checkpoint(tmp_path, {"x": np.zeros(1)})
    with pytest.raises(ValueError, match="keep=0"):
        ckpt.save_checkpoint(tmp_path, 1, {"x": np.zeros(1)}, keep=0)


def test_relative_run_dir_round_trip(tmp_path, monkeypatch):
    """Orbax refuses relative paths; run dirs given relative to the cwd (the CLI's default) must work."""
    import jax.numpy as jnp

    from symmgrid_mjx import checkpoint as ck

    monkeypatch.chdir(tmp_path)
    state = {"w": jnp.arange(3.0), "step": jnp.asarray(7)}
    path = ck.save_checkpoint("runs/rel", 7, state)
    assert path.is_absolute() and ck.latest_checkpoint("runs/rel") == path
    restored, meta = ck.restore_checkpoint("runs/rel", state)
    assert meta["step"] == 7 and float(restored["w"][2]) == 2.0


def test_named_policies_round_trip(tmp_path: Path) -> None:
    """A reset-free run's checkpoint: the policy (forward) plus a named "backward" one, each restored by name."""
    fw, bw = _state(0)["agent"].policy_params(), _state(1)["agent"].policy_params()
    path = ckpt.save_checkpoint(tmp_path, 5, {"step": np.int32(5)}, policy=fw, policies={"backward": bw})
    assert (path / "policy_backward").is_dir() and ckpt.policy_names(tmp_path) == ["backward"]
    trees, _, _ = ckpt.restore_policy(tmp_path)
    trees_bw, _, _ = ckpt.restore_policy(tmp_path, "backward")
    _assert_trees_equal(trees, {"encoder": fw.encoder, "actor": fw.actor})
    _assert_trees_equal(trees_bw, {"encoder": bw.encoder, "actor": bw.actor})
    with pytest.raises(ValueError, match="policy 'sideways' is invalid.*allowed: backward"):
        ckpt.restore_policy(tmp_path, "sideways")
    with pytest.raises(ValueError, match="name 'Bad Name' is invalid"):
        ckpt.save_checkpoint(tmp_path, 6, {"step": np.int32(6)}, policy=fw, policies={"Bad Name": bw})
    one = ckpt.save_checkpoint(tmp_path / "one", 1, {"step": np.int32(1)}, policy=fw)
    assert ckpt.policy_names(one) == []
    with pytest.raises(ValueError, match="it holds one policy"):
        ckpt.restore_policy(one, "backward")
