"""GPU-batched MuJoCo-MJX simulations of the FR3 tasks: the env contract (`base`), rendering (`render`,
`culling`), MuJoCo C physics (`host_physics`), the model (`assets`), tasks, experts and demos.

Importing it registers `base.wait_for_device_work` with atexit (a script ending while a dispatched
MJX-Warp step still runs would otherwise hang at exit)."""

from symmgrid_mjx.envs.base import BatchedEnv, Env, EnvConfig, Task
from symmgrid_mjx.envs.registry import available_tasks, get_task, make_batched_env, make_env

__all__ = ["BatchedEnv", "Env", "EnvConfig", "Task", "available_tasks", "get_task", "make_batched_env", "make_env"]
