"""Task registry: one record per task (SERL params, task hooks, scripted expert) and `make_env`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from symmgrid_mjx.envs.base import BatchedEnv, Env, EnvConfig, Task
from symmgrid_mjx.robot import serl


@dataclasses.dataclass(frozen=True)
class TaskRecord:
    name: str
    params: serl.TaskParams
    task_cls: type[Task]
    expert: Callable | None


def _records() -> dict[str, TaskRecord]:
    from symmgrid_mjx.envs import experts
    from symmgrid_mjx.envs.tasks.cable_route import CableRouteTask
    from symmgrid_mjx.envs.tasks.object_relocation import ObjectRelocationTask
    from symmgrid_mjx.envs.tasks.peg_insert import PegInsertTask, PegReachTask

    return {
        "peg_insert": TaskRecord("peg_insert", serl.PEG_INSERT, PegInsertTask, experts.peg_insert_expert),
        "peg_reach": TaskRecord("peg_reach", serl.PEG_REACH, PegReachTask, experts.peg_reach_expert),
        "cable_route": TaskRecord("cable_route", serl.CABLE_ROUTE, CableRouteTask, experts.cable_route_expert),
        "object_relocation": TaskRecord("object_relocation", serl.OBJECT_RELOCATION, ObjectRelocationTask,
                                        experts.object_relocation_expert),
    }


def available_tasks() -> tuple[str, ...]:
    return tuple(sorted(_records()))


def get_task(name: str) -> TaskRecord:
    recs = _records()
    if name not in recs:
        known = ", ".join(sorted(recs))
        hint = " (specified in serl.py but not simulated yet)" if (
            name in serl.TASK_PARAMS) else ""
        raise ValueError(f"unknown or unsimulated task {name!r}{hint}; allowed: {known}")
    return recs[name]


def make_env(config: EnvConfig, num_worlds: int = 1, render_devices: list[str] | None = None) -> Env:
    return Env(config, get_task(config.task).task_cls, num_worlds=num_worlds, render_devices=render_devices)


def make_batched_env(config: EnvConfig, num_worlds: int) -> BatchedEnv:
    return BatchedEnv(make_env(config, num_worlds))
