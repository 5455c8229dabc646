"""Every registered task builds, resets and steps with its cameras (2 worlds, 16x16, impl="c")."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.envs import BatchedEnv, EnvConfig, available_tasks, get_task, make_env

WORLDS, RES = 2, 16


@pytest.mark.slow
@pytest.mark.parametrize("task", available_tasks())
def test_task_resets_and_steps(task):
    env = make_env(EnvConfig(task=task, image_size=RES, impl="c"), num_worlds=WORLDS)
    be = BatchedEnv(env)
    s = be.reset(jax.random.PRNGKey(0))
    act = jax.random.uniform(jax.random.PRNGKey(1), (WORLDS, env.action_size), minval=-1.0, maxval=1.0)
    for i in range(2):
        s = be.step(s, act, jax.random.PRNGKey(2 + i))
    cams = get_task(task).params.cameras
    assert cams and set(s.obs) == {"state", *cams}
    assert s.obs["state"].shape == (WORLDS, 19) and np.all(np.isfinite(np.asarray(s.obs["state"])))
    for cam in cams:
        assert s.obs[cam].shape == (WORLDS, RES, RES, 3) and s.obs[cam].dtype == jnp.uint8
        assert np.asarray(s.obs[cam]).std() > 0  # a rendered scene, not a blank image
    for x in (s.reward, s.done, *s.metrics.values()):
        assert x.shape == (WORLDS,) and np.all(np.isfinite(np.asarray(x)))
    assert np.all(np.isfinite(np.asarray(s.pipeline_state.qpos)))
