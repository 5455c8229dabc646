"""Peg insertion: a capsule peg held in the closed hand goes into a square hole (1.5 mm clearance).

Owns the task's scene names, SERL's sparse pose reward and the privileged info (peg tip, hole, target,
contact) that experts and metrics read. Pure, jittable hooks called by `envs.base.Env`.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import mujoco
from mujoco import mjx

from symmgrid_mjx.envs.base import Task
from symmgrid_mjx.robot import serl

PEG_RADIUS = 0.01
PEG_TIP_BELOW_TCP = 0.03
HOLE_HALF_WIDTH = 0.01075
HOLE_DEPTH = 0.025


class PegInsertTask(Task):
    scene = "peg_insert"
    tool = "peg_insert_tool"
    ENCODER_POINTS = ("hole_bottom",)

    def __init__(self, m: mujoco.MjModel, params: serl.TaskParams) -> None:
        super().__init__(m, params)
        self.tip_site = m.site("tool/peg_tip").id
        self.hole_site = m.site("hole_bottom").id
        self.target7 = serl.pose6_to_pose7(jnp.asarray(params.target_pose, jnp.float32))

    def finger_opening(self) -> float:
        return PEG_RADIUS  # closed on the peg

    def reward(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        return {"success": serl.pose_reward(tcp_pose7, self.params)}

    def privileged(self, d: mjx.Data) -> dict[str, jnp.ndarray]:
        tip = d.site_xpos[self.tip_site]
        hole = d.site_xpos[self.hole_site]
        hole_axis = d.site_xmat[self.hole_site].reshape(3, 3)[:, 2]
        depth = jnp.dot(hole - tip, hole_axis)  # > 0: tip above the hole bottom
        return {
            "peg_tip": tip,
            "hole_bottom": hole,
            "target_pose": self.target7,
            "peg_depth_to_go": depth,
        }


class PegReachTask(PegInsertTask):
    """Simplified variant (not SERL's): bring the TCP within 1.5 cm of a goal 5.8 cm from the reset.

    The goal is a fixed offset from each episode's reset pose, so it is fixed in the relative frame and
    the task is learnable from `state` alone; used by the CPU end-to-end test of the learner.
    """

    GOAL_OFFSET = (0.03, -0.03, -0.04)  # from the reset pose, base frame
    RADIUS = 0.015

    def reward(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        ok = self.goal_distance(d, tcp_pose7, info) < self.RADIUS
        return {"success": ok.astype(jnp.float32)}

    def goal_distance(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        return jnp.linalg.norm(tcp_pose7[:3] - (info["reset_pose"][:3] + jnp.asarray(self.GOAL_OFFSET)))

    def goal_angle(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        return jnp.zeros((), jnp.float32)  # its success has no angle condition
