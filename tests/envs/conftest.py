"""Session-scoped compiled envs shared by the env tests (small worlds and images on CPU)."""

import jax
import pytest

from symmgrid_mjx.envs import BatchedEnv, EnvConfig, make_env

NUM_WORLDS = 4


@pytest.fixture(scope="session")
def peg_env():
    return make_env(EnvConfig(task="peg_insert", image_size=32), num_worlds=NUM_WORLDS)


@pytest.fixture(scope="session")
def peg_batched(peg_env):
    return BatchedEnv(peg_env)


@pytest.fixture(scope="session")
def peg_reset_state(peg_batched):
    return peg_batched.reset(jax.random.PRNGKey(0))
