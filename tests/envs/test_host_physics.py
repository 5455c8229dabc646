"""impl="c": MuJoCo C physics through a host callback agrees with `mujoco.mj_step` and with MJX-Warp."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from symmgrid_mjx.envs.host_physics import HostPhysics

NUM_WORLDS = 4  # matches conftest.NUM_WORLDS


@pytest.fixture(scope="module")
def c_batched(c_rendered):
    be = c_rendered("peg_insert")  # 32^2, impl="c", NUM_WORLDS worlds: test_env_tasks' env too
    assert be.num_worlds == NUM_WORLDS and be.env.config.image_size == 32
    return be


def _moving_data(env, n: int) -> tuple[mujoco.MjData, list[np.ndarray]]:
    """n host states near the reset pose, with velocities and bias-compensating controls."""
    m = env.mj_model
    rng = np.random.default_rng(0)
    states = []
    for _ in range(n):
        d = env.nominal_reset_data()
        d.qvel[:7] = rng.uniform(-0.3, 0.3, 7)
        mujoco.mj_forward(m, d)
        d.ctrl[:7] = d.qfrc_bias[:7] + rng.uniform(-2, 2, 7)
        states.append(np.concatenate([d.qpos, d.qvel, d.ctrl]).astype(np.float32))
    return m, states


def test_host_step_matches_mj_step_batched_or_not(peg_env):
    m, states = _moving_data(peg_env, 3)
    host = HostPhysics(m, nthread=2)
    nq, nv = m.nq, m.nv
    d0 = mjx.make_data(m, impl="warp")

    def put(x):
        return d0.replace(qpos=x[:nq], qvel=x[nq : nq + nv], ctrl=x[nq + nv :])

    def two_steps(x):
        return host.step(host.step(put(x)))

    batched = jax.jit(jax.vmap(two_steps))(jnp.asarray(np.stack(states)))
    for i, x in enumerate(states):
        alone = jax.jit(two_steps)(jnp.asarray(x))
        for f in ("qpos", "qvel", "qfrc_bias", "geom_xmat", "sensordata"):
            np.testing.assert_array_equal(np.asarray(getattr(batched, f)[i]), np.asarray(getattr(alone, f)))
        ref = mujoco.MjData(m)
        ref.qpos[:], ref.qvel[:], ref.ctrl[:] = x[:nq], x[nq : nq + nv], x[nq + nv :]
        mujoco.mj_step(m, ref)
        for f in ("qpos", "qvel", "qacc_warmstart"):  # as the callback rounds the state between calls
            getattr(ref, f)[:] = getattr(ref, f).astype(np.float32)
        mujoco.mj_step(m, ref)
        np.testing.assert_allclose(np.asarray(alone.qpos), ref.qpos, atol=1e-6)
        np.testing.assert_allclose(np.asarray(alone.qvel), ref.qvel, atol=1e-4)
        # derived fields describe the state before the last step, as with mj_step and mjx.step
        np.testing.assert_allclose(np.asarray(alone.qfrc_bias), ref.qfrc_bias, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(alone.geom_xmat).reshape(-1), ref.geom_xmat.reshape(-1), atol=1e-6)
        np.testing.assert_allclose(np.asarray(alone._impl.light_xpos), ref.light_xpos, atol=1e-6)
    assert float(jnp.abs(batched.time - 2 * m.opt.timestep).max()) < 1e-7


@pytest.mark.slow
def test_c_env_matches_warp_env(peg_batched, c_batched):
    """Same keys and actions: the same observations to float32 noise, and the same images."""
    key = jax.random.PRNGKey(0)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (4, NUM_WORLDS, 6), minval=-1.0, maxval=1.0)
    obs = {}
    for name, be in (("warp", peg_batched), ("c", c_batched)):
        s = be.reset(key)
        seq = [jax.tree.map(np.asarray, s.obs)]
        for t in range(acts.shape[0]):
            s = be.step(s, acts[t], jax.random.fold_in(key, t))
            seq.append(jax.tree.map(np.asarray, s.obs))
        obs[name] = seq
    assert c_batched.env.backend == "mujoco-c" and peg_batched.env.backend == "mjx-warp"
    for t, (w, c) in enumerate(zip(obs["warp"], obs["c"], strict=True)):
        np.testing.assert_allclose(c["state"], w["state"], atol=1e-3, err_msg=f"step {t}")
        for cam in ("wrist_1", "wrist_2"):
            same = np.mean(np.all(c[cam] == w[cam], axis=-1))
            assert same > 0.995, (t, cam, same)
    moved = np.abs(obs["c"][-1]["state"] - obs["c"][0]["state"]).max()
    assert moved > 1e-3  # the actions moved the arm: the comparison is not between two resting states
