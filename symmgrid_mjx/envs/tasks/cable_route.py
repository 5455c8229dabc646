"""Cable routing: the hand holds a cable whose far end a light nut keeps snug; routing presses it past the
sprung lips of a clip on the table (`assets/cable_route.xml`, `assets/cable_route_tool.xml`).

Owns the task's scene names, the cable's and the clip's dimensions (the numbers the scene is built from),
the geometric success (the cable's axis crosses the clip's mid-plane inside the slot, below the lips), the
privileged info an expert reads (where the cable crosses the clip, the clip's frame, the target) and the
cable's reset shape. Pure, jittable hooks called by `envs.base.Env`; ids are cached from the MjModel.
"""

from __future__ import annotations

import re
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from symmgrid_mjx.envs.base import Task
from symmgrid_mjx.robot import fr3, serl

# The cable (assets/cable_route_tool.xml), in the TCP frame: x along the cable, z the approach direction.
CABLE_RADIUS = 0.003
STUB_HALF = 0.012  # the held stub spans x = +-12 mm, rigid in the fingers
LINK_LENGTH = 0.01
NUM_LINKS = 7  # each on a pair of bending hinges (about the TCP frame's z, then y)
BEND_STIFFNESS = 0.1  # N m / rad per joint (EI = 1e-3 N m^2)
NUT_PULL = 0.4  # N, the string's constant pull on the free end towards the guide
# The clip (assets/cable_route.xml), in its frame: origin at the seat (the cable's axis, CLIP_FROM_TCP along
# the cable from the TCP at SERL's target pose), x across the slot, y along it, z up. Inside, the slot is
# 6.6 mm wide with its floor 1 mm under the seated cable; above, two sprung lips (rounded bars on slides,
# preloaded against their stops) leave a 5 mm entrance for the 6 mm cable.
CLIP_FROM_TCP = 0.025
SLOT_HALF_WIDTH = 0.0033
SLOT_FLOOR = -0.004
SLOT_HALF_LENGTH = 0.005
LIP_X = 0.004  # the lips' axes at rest: x = +-LIP_X, z = LIP_Z
LIP_Z = 0.0045
LIP_RADIUS = 0.0015
LIP_TOP = LIP_Z + LIP_RADIUS
# Seated: the cable's top is below the lips' axes (the entrance's narrowest point), so it was pressed
# past the lips, which now hold it in.
SEATED_BELOW = LIP_Z - CABLE_RADIUS
# The reset bends the cable from the hand towards the guide, most of the bend at the hand, decaying over
# sqrt(EI / pull), the length over which a cable under tension forgets its clamped direction.
_BEND_DECAY = float(np.sqrt(BEND_STIFFNESS * LINK_LENGTH / NUT_PULL))
_TARGET_TOL = (0.001, 0.01)  # m, rad: how well params.target_pose must put the cable into the clip


class CableRouteTask(Task):
    scene = "cable_route"
    tool = "cable_route_tool"
    GOAL_ANGLE = False  # the success is the rope seated, whatever the TCP's orientation

    def __init__(self, m: mujoco.MjModel, params: serl.TaskParams) -> None:
        super().__init__(m, params)
        try:
            self.arm_qpos = np.array([int(m.joint(n).qposadr[0]) for n in fr3.ARM_JOINTS])
            links = range(1, NUM_LINKS + 1)
            self.bend_z_qpos = np.array([int(m.joint(f"tool/bend{i}_z").qposadr[0]) for i in links])
            self.bend_y_qpos = np.array([int(m.joint(f"tool/bend{i}_y").qposadr[0]) for i in links])
            # The cable's axis as a polyline: the TCP (the stub's middle), each link's root, the free end.
            self.node_bodies = np.array([m.body("tool/cable").id] + [m.body(f"tool/link{i}").id for i in links])
            self.end_site = m.site("tool/rope_end").id
            seat_site, guide_site = m.site("clip_seat").id, m.site("guide").id
        except KeyError as e:  # MuJoCo's: "Invalid name 'x'. Valid names: [...]"
            name = re.search(r"name '([^']*)'", str(e))
            raise ValueError(f"cable_route: the model has no {name.group(1) if name else 'cable'!r}; allowed: the "
                             f"scene {self.scene!r} with the tool {self.tool!r}") from None
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        self.seat = np.array(d.site_xpos[seat_site], np.float32)
        self.clip_rot = np.array(d.site_xmat[seat_site].reshape(3, 3), np.float32)
        self.guide = np.array(d.site_xpos[guide_site], np.float32)
        self.target7 = serl.pose6_to_pose7(jnp.asarray(params.target_pose, jnp.float32))
        w = np.exp(-np.arange(NUM_LINKS) * LINK_LENGTH / _BEND_DECAY)
        self.bend_weights = (w / w.sum()).astype(np.float32)
        self._check_target(params)

    def _check_target(self, params: serl.TaskParams) -> None:
        """ValueError (one line) unless the target pose holds the straight cable in the clip's seat."""
        rot = np.asarray(serl.euler_xyz_to_mat(np.asarray(params.target_pose[3:], np.float64)))
        seat = np.asarray(params.target_pose[:3]) + CLIP_FROM_TCP * rot[:, 0]
        miss = float(np.linalg.norm(seat - self.seat))
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]) - np.arctan2(self.clip_rot[1, 1], self.clip_rot[0, 1]))
        yaw = abs((yaw + np.pi) % (2 * np.pi) - np.pi)
        if miss > _TARGET_TOL[0] or yaw > _TARGET_TOL[1]:
            raise ValueError(f"cable_route: params.target_pose={tuple(params.target_pose)} puts the cable "
                             f"{miss * 1e3:.1f} mm and {yaw:.3f} rad off the clip's seat; allowed: within "
                             f"{_TARGET_TOL[0] * 1e3:g} mm and {_TARGET_TOL[1]:g} rad (serl.CABLE_ROUTE's target)")

    # ------------------------------------------------------------------ reset
    def finger_opening(self) -> float:
        return CABLE_RADIUS  # closed on the cable

    def reset_objects(self, rng: jax.Array, qpos: jnp.ndarray) -> jnp.ndarray:
        """Bend the cable from the hand towards the guide (about its shape under the nut's pull)."""
        pos, rot = fr3.tcp_fk(qpos[self.arm_qpos])
        root = pos + rot[:, 0] * STUB_HALF
        d = rot.T @ (jnp.asarray(self.guide) - root)
        d = d / jnp.linalg.norm(d)
        yaw = jnp.arctan2(d[1], d[0])
        pitch = -jnp.arcsin(jnp.clip(d[2], -1.0, 1.0))
        w = jnp.asarray(self.bend_weights)
        return qpos.at[self.bend_z_qpos].set(yaw * w).at[self.bend_y_qpos].set(pitch * w)

    # ------------------------------------------------------------------ geometry
    def cable_nodes(self, d: mjx.Data) -> jnp.ndarray:
        """(NUM_LINKS + 2, 3) the cable's axis from the TCP to its free end, base frame."""
        return jnp.concatenate([d.xpos[self.node_bodies], d.site_xpos[self.end_site][None]], 0)

    def cable_in_clip(self, d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Where the cable's axis crosses the clip's mid-plane (y = 0), in the clip frame (3,), the crossing
        nearest the seat; the node nearest the plane where it does not cross. And () whether it crosses."""
        p = (self.cable_nodes(d) - jnp.asarray(self.seat)) @ jnp.asarray(self.clip_rot)
        a, b = p[:-1], p[1:]
        ya, yb = a[:, 1], b[:, 1]
        crosses = (ya * yb <= 0) & (ya != yb)
        t = jnp.clip(ya / jnp.where(crosses, ya - yb, 1.0), 0.0, 1.0)
        pts = a + t[:, None] * (b - a)
        i = jnp.argmin(jnp.where(crosses, jnp.linalg.norm(pts, axis=1), jnp.inf))
        nearest = p[jnp.argmin(jnp.abs(p[:, 1]))]
        any_cross = jnp.any(crosses)
        return jnp.where(any_cross, pts[i], nearest), any_cross

    def seated(self, d: mjx.Data) -> jnp.ndarray:
        """() float32 in {0, 1}: the cable is in the slot, below the lips."""
        x, crosses = self.cable_in_clip(d)
        ok = crosses & (jnp.abs(x[0]) < SLOT_HALF_WIDTH) & (x[2] < SEATED_BELOW) & (x[2] > SLOT_FLOOR)
        return ok.astype(jnp.float32)

    # ------------------------------------------------------------------ hooks
    def reward(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        return {"success": self.seated(d)}

    def privileged(self, d: mjx.Data) -> dict[str, jnp.ndarray]:
        x, _ = self.cable_in_clip(d)
        return {
            "cable_at_clip": x,  # clip frame: x across the slot, z up from the seat
            "clip_seat": jnp.asarray(self.seat),
            "clip_rot": jnp.asarray(self.clip_rot),  # columns: the clip's x, y, z in the base frame
            "target_pose": self.target7,
        }

    def goal_distance(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        """() m: from the clip's seat to the nearest point of the cable's axis."""
        p = self.cable_nodes(d) - jnp.asarray(self.seat)
        a, ab = p[:-1], p[1:] - p[:-1]
        t = jnp.clip(-jnp.sum(a * ab, 1) / jnp.maximum(jnp.sum(ab * ab, 1), 1e-12), 0.0, 1.0)
        return jnp.min(jnp.linalg.norm(a + t[:, None] * ab, axis=1))
