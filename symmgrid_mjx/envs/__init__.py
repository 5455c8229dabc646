"""GPU-batched MuJoCo-MJX simulations of the FR3 tasks (see base.py for the env contract)."""

from symmgrid_mjx.envs.base import BatchedEnv, Env, EnvConfig, Task
from symmgrid_mjx.envs.registry import available_tasks, get_task, make_batched_env, make_env

__all__ = ["BatchedEnv", "Env", "EnvConfig", "Task", "available_tasks", "get_task", "make_batched_env", "make_env"]
