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


@pytest.fixture(scope="session")
def c_rendered():
    """`c_rendered(task)`: the task with its cameras at 32^2 under impl="c", NUM_WORLDS worlds, built on first
    use and kept, so test_env_tasks, test_host_physics and the task files' image tests share one compiled
    `reset` and `step` per task (each compile is 10-20 s on 2 cores)."""
    made = {}

    def get(task: str) -> BatchedEnv:
        if task not in made:
            made[task] = BatchedEnv(make_env(EnvConfig(task=task, image_size=32, impl="c"), num_worlds=NUM_WORLDS))
        return made[task]

    return get
