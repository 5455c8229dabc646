"""brax's contract on the state-only env: its training wrappers roll episodes (auto-reset included) and
its PPO trains a few iterations on the reach variant. impl="c" physics: the cheapest on CPU."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo

from symmgrid_mjx.envs import EnvConfig, make_env

EPISODE = 4  # brax's EpisodeWrapper length in the rollout test


@pytest.fixture(scope="module")
def reach_env():
    return make_env(EnvConfig(task="peg_reach", cameras=(), impl="c"), num_worlds=1)


@pytest.mark.slow
def test_brax_wrap_rolls_episodes_and_auto_resets_exactly(reach_env):
    """`wrap` adds info entries (`first_obs`, `episode_metrics`, ...) that `Env.step` must carry through a
    jitted scan; after brax's auto-reset the world restarts as the first episode did (same actions, same
    observations), controller state included, though brax restores only `pipeline_state` and `obs`."""
    env = brax_training.wrap(reach_env, episode_length=EPISODE, action_repeat=1)
    n = 2
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    act = jnp.zeros((n, 6)).at[:, 0].set(-1.0).at[:, 2].set(-0.5)  # away from the reach goal: no success

    def rollout(state):
        def body(s, _):
            s = env.step(s, act)
            return s, (s.obs["state"], s.reward, s.done, s.info["steps"])

        return jax.lax.scan(body, state, None, length=3 * EPISODE)

    final, (obs, reward, done, steps) = jax.jit(rollout)(state)
    assert set(final.info) >= {"first_obs", "first_pipeline_state", "episode_metrics", "episode_done",
                               "reset_pose", "controller"}
    assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(reward)))
    done = np.asarray(done)[:, 0]
    assert done[EPISODE - 1] == 1.0 and done[:EPISODE - 1].sum() == 0  # the episode length ends it
    assert done.sum() >= 2  # and later episodes end too
    # brax resets on the step that ends an episode (it returns the first state's obs); the steps after it
    # repeat the first episode's.
    obs, reset_obs = np.asarray(obs), np.asarray(state.obs["state"])
    np.testing.assert_allclose(obs[EPISODE - 1], reset_obs, atol=1e-6)
    np.testing.assert_allclose(obs[EPISODE : 2 * EPISODE - 1], obs[: EPISODE - 1], atol=1e-4)
    assert np.abs(obs[EPISODE - 2] - reset_obs).max() > 1e-3  # the arm did move within an episode
    np.testing.assert_array_equal(np.asarray(steps)[:, 0], [1, 2, 3, 4] * 3)


def _device_put_replicated(x, devices):
    """For `jax.device_put_replicated` (removed in jax 0.10, still called by brax 0.14's PPO): one copy per
    device along a new leading axis, left for pmap to place."""
    return jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)


@pytest.mark.slow
def test_brax_ppo_trains_a_few_iterations(reach_env, monkeypatch):
    if not hasattr(jax, "device_put_replicated"):
        monkeypatch.setattr(jax, "device_put_replicated", _device_put_replicated, raising=False)
    factory = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16),
                                value_hidden_layer_sizes=(16, 16))
    evals = []
    make_policy, params, metrics = ppo.train(
        environment=reach_env, num_timesteps=80, episode_length=20, num_envs=4, batch_size=4,
        num_minibatches=1, unroll_length=5, num_updates_per_batch=1, num_evals=1, num_eval_envs=4,
        network_factory=factory, normalize_observations=True, use_pmap_on_reset=False, seed=0,
        progress_fn=lambda step, m: evals.append((step, m)),
    )  # num_evals=1: the one training epoch, then one eval (brax's step-0 eval compiled its evaluator anew: 15 s)
    assert params is not None and len(evals) == 1 and evals[-1][0] >= 80
    for _, m in evals:
        assert "eval/episode_reward" in m
        assert all(np.all(np.isfinite(np.asarray(v))) for v in m.values()), m
    policy = make_policy(params, deterministic=True)
    obs = {"state": jnp.zeros((1, 19))}
    action, _ = policy(obs, jax.random.PRNGKey(0))
    assert action.shape == (1, 6) and np.all(np.isfinite(np.asarray(action)))
