"""policy_apply (deterministic = tanh(mean), input forms), the spec and its check, load_policy."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from agent_testutil import A, B, make_batch, tiny_agent

from symmgrid_mjx import checkpoint as ckpt
from symmgrid_mjx import policy as pol
from symmgrid_mjx.agents import networks as nets


def _mean_action(agent, obs) -> np.ndarray:
    cfg = agent.config.network

    def mean(encoder, actor, obs):  # jitted: op by op, the convs compile one primitive at a time
        return nets.actor_dist(cfg, actor, nets.encode(cfg, encoder, obs))[0]

    return np.tanh(np.asarray(jax.jit(mean)(agent.critic["encoder"], agent.actor, obs)))


def test_deterministic_equals_squashed_mean_and_input_forms() -> None:
    agent = tiny_agent()
    obs = make_batch(5)["observations"]
    want = _mean_action(agent, obs)
    got = pol.policy_apply_jit(agent, obs)
    assert got.shape == (B, A)
    np.testing.assert_allclose(got, want, atol=1e-5)
    single = jax.tree.map(lambda x: x[3], obs)
    np.testing.assert_allclose(pol.policy_apply_jit(agent, single), want[3], atol=1e-5)  # (A,)
    horizon = jax.tree.map(lambda x: x[:, None], obs)  # SERL's (B, 1, ...)
    np.testing.assert_allclose(pol.policy_apply_jit(agent.policy_params(), horizon), want, atol=1e-5)
    assert pol.policy_apply_jit(agent, single).shape == (A,)


def test_stochastic_needs_rng_and_stays_in_bounds() -> None:
    agent = tiny_agent()
    obs = make_batch(6)["observations"]
    with pytest.raises(ValueError, match="rng"):
        pol.policy_apply(agent, obs, deterministic=False)
    a1 = pol.policy_apply_jit(agent, obs, jax.random.PRNGKey(0), deterministic=False)
    a2 = pol.policy_apply_jit(agent, obs, jax.random.PRNGKey(1), deterministic=False)
    assert a1.shape == (B, A) and float(jnp.abs(a1).max()) <= 1.0
    assert not np.allclose(a1, a2)


def test_bad_observation_shapes_are_refused() -> None:
    agent = tiny_agent()
    obs = make_batch(7)["observations"]
    with pytest.raises(ValueError, match="lacks keys"):
        pol.policy_apply(agent, {k: v for k, v in obs.items() if k != "wrist_2"})
    with pytest.raises(ValueError, match="inconsistent"):
        pol.policy_apply(agent, {**obs, "wrist_1": obs["wrist_1"][0]})


def test_spec_from_observation_and_compatibility_check() -> None:
    obs = jax.tree.map(lambda x: x[0], make_batch(0)["observations"])
    spec = pol.spec_from_observation(obs, A, "peg_insert")
    assert spec.obs_dict()["wrist_1"] == ((32, 32, 3), "uint8")
    assert spec.obs_dict()["state"] == ((19,), "float32")
    horizon = pol.spec_from_observation(jax.tree.map(lambda x: x[None], obs), A, "peg_insert")
    batched = pol.spec_from_observation(make_batch(0)["observations"], A, "peg_insert", batched=True)
    assert horizon == spec == batched
    assert pol.PolicySpec.from_json(spec.to_json()) == spec
    pol.check_spec_compatible(spec, spec.to_dict())
    other = pol.spec_from_observation({**obs, "wrist_1": np.zeros((64, 64, 3), np.uint8)}, 7, "cable_route")
    with pytest.raises(ValueError) as e:
        pol.check_spec_compatible(spec, other)
    msg = str(e.value)
    assert "\n" not in msg
    wants = ("task 'peg_insert' != 'cable_route'", "action_dim 6 != 7",
             "wrist_1 [32, 32, 3]/uint8 != [64, 64, 3]")
    for part in wants:
        assert part in msg, msg
    with pytest.raises(ValueError, match="front only in second"):
        extra = pol.spec_from_observation({**obs, "front": obs["wrist_1"]}, A, "peg_insert")
        pol.check_spec_compatible(spec, extra)


def test_load_policy_from_run_dir_matches_policy_apply(tmp_path: Path) -> None:
    agent = tiny_agent()
    obs = make_batch(8)["observations"]
    single = jax.tree.map(lambda x: np.asarray(x[0]), obs)
    spec = pol.spec_from_observation(single, A, "peg_insert")
    ckpt.save_checkpoint(tmp_path, 10, {"agent": agent, "env_steps": 10}, spec=spec)
    policy = pol.load_policy(tmp_path)
    assert policy.spec == spec and policy.params.config == agent.config.network
    want = np.asarray(pol.policy_apply_jit(agent, single))
    got = policy(single)
    assert got.shape == (A,) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(policy(jax.tree.map(lambda x: x[None], single)), want, atol=1e-6)  # horizon 1
    with pytest.raises(ValueError, match="wrist_1"):
        policy({**single, "wrist_1": np.zeros((16, 16, 3), np.uint8)})
