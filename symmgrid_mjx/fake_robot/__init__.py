"""A simulated FR3 behind SERL's franka_server HTTP API (spec/SERL_INTERFACE.md §1), for tests and demos.

`sim` owns the simulation (`FakeRobot`: CPU MuJoCo in real time, or in lockstep with the requests, with
the jitted JAX impedance controller, cameras drawn by `mjx.render`), `server` the HTTP front end
(`serve`, `FakeRobotServer`: routes, counters, request log, fault injection), `cli` the command
(`main(argv)`: `python -m symmgrid_mjx fake-robot`), and
`process` a child-process launcher (`FakeRobotProcess`). Importing this package loads neither MuJoCo
nor JAX: the simulator's names load on first use, so `main` checks its arguments (and the launcher
starts) without that cost.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from symmgrid_mjx.fake_robot.cli import main
from symmgrid_mjx.fake_robot.process import FakeRobotProcess

if TYPE_CHECKING:
    from symmgrid_mjx.fake_robot.server import FakeRobotServer, serve
    from symmgrid_mjx.fake_robot.sim import BadRequest, FakeRobot

_LAZY = {"FakeRobot": "sim", "BadRequest": "sim", "FakeRobotServer": "server", "serve": "server"}

__all__ = ["BadRequest", "FakeRobot", "FakeRobotProcess", "FakeRobotServer", "main", "serve"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"symmgrid_mjx.fake_robot.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'symmgrid_mjx.fake_robot' has no attribute {name!r}")
