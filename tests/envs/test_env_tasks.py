"""Every registered task builds, resets and steps with its cameras (4 worlds, 32x32, impl="c": the session's
`c_rendered` envs, whose compiled programs the task files' image tests reuse)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.envs import available_tasks, get_task

WORLDS, RES = 4, 32  # conftest.NUM_WORLDS, the image size of `c_rendered`


@pytest.mark.slow
@pytest.mark.parametrize("task", available_tasks())
def test_task_resets_and_steps(task, c_rendered):
    be = c_rendered(task)
    env = be.env
    assert env.config.task == task and env.config.image_size == RES and be.num_worlds == WORLDS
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
