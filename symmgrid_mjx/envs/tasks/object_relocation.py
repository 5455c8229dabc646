"""Object relocation (SERL's bin relocation): a soft ball goes from one tray to the other and back, reset-free
(`assets/object_relocation.xml`).

Owns the task's scene names, the ball's and the trays' dimensions (the numbers the scene is built from), the
direction convention (SERL's `task_id`: 0 forward, tray 0 to tray 1; 1 backward; the env keeps it in
`info["task_id"]` and `Env.reset_keep_objects` flips it after a success), the privileged success (the ball
inside the goal tray, resting, the fingers open), the reward (that success minus SERL's gripper penalty
per effective gripper command), the privileged info an expert reads, the ball's reset and what a
reset-free start keeps of it. Pure, jittable hooks called by `envs.base.Env`; ids are cached from the
MjModel in the constructor.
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

# The ball and the trays (assets/object_relocation.xml); tray k is the start of task_id k.
BALL_RADIUS = 0.02
FLOOR_Z = 0.042  # the trays' floor (top of the plinth), base frame
TRAY_INNER_HALF = (0.08, 0.075)  # x, y: the floor inside the walls
WALL_HEIGHT = 0.03
NUM_TRAYS = 2
RESET_NOISE = 0.005  # m: the ball's xy at a reset, uniform around its tray's centre
# Success: the ball's centre over the goal tray's floor and below its walls' top, slower than this, and the
# fingers this much wider than the ball (open, not holding it).
RESTING_SPEED = 0.03  # m/s
OPEN_CLEARANCE = 0.01  # m, summed over both fingers
# The pads' middle is 20 mm above the TCP (fr3.xml: finger geoms 58.4 + 25 mm below the hand, the TCP 103.4).
PAD_ABOVE_TCP = 0.02
FINGERTIP_BELOW_TCP = 0.002


class ObjectRelocationTask(Task):
    scene = "object_relocation"
    tool = None
    reset_free = True
    PEAK_METRICS = ("ball_lifted",)
    GOAL_ANGLE = False
    ENCODER_POINTS = ("ball_pos",)
    homography_plane_z = FLOOR_Z  # the front camera's warp is exact on the trays' floor, where the ball rests

    def __init__(self, m: mujoco.MjModel, params: serl.TaskParams) -> None:
        super().__init__(m, params)
        try:
            ball = m.joint("ball")
            self.ball_body = m.body("ball").id
            tray_sites = [m.site(f"tray{k}").id for k in range(NUM_TRAYS)]
            self.arm_qpos = np.array([int(m.joint(n).qposadr[0]) for n in fr3.ARM_JOINTS])
            self.finger_qpos = np.array([int(m.joint(f"fr3_finger_joint{i}").qposadr[0]) for i in (1, 2)])
        except KeyError as e:  # MuJoCo's: "Invalid name 'x'. Valid names: [...]"
            name = re.search(r"name '([^']*)'", str(e))
            raise ValueError(f"object_relocation: the model has no {name.group(1) if name else 'ball'!r}; allowed: "
                             f"the scene {self.scene!r}") from None
        self.ball_qpos = int(ball.qposadr[0]) + np.arange(7)
        self.ball_dof = int(ball.dofadr[0]) + np.arange(6)
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        self.tray_centres = np.array([d.site_xpos[s] for s in tray_sites], np.float32)  # floor centres
        self.rest_points = self.tray_centres + np.array([0.0, 0.0, BALL_RADIUS], np.float32)
        self._check_params(params)

    def _check_params(self, params: serl.TaskParams) -> None:
        """ValueError (one line) unless `params` fit the scene: a 7-D action, one reset per tray above it, a
        lowest TCP whose fingertips clear the floor and whose pads reach the ball's middle."""
        if params.gripper_closed:
            raise ValueError("object_relocation: params.gripper_closed=True is invalid; allowed: False (the gripper "
                             "is part of the action)")
        if params.num_trays != NUM_TRAYS:
            raise ValueError(f"object_relocation: params.reset_y_offsets={params.reset_y_offsets!r} is invalid; "
                             f"allowed: {NUM_TRAYS} offsets, one per tray (serl.OBJECT_RELOCATION's)")
        half = np.asarray(TRAY_INNER_HALF)
        for k in range(NUM_TRAYS):
            xy = np.asarray(params.tray_reset_pose(k)[:2])
            if np.any(np.abs(xy - self.tray_centres[k, :2]) > half):
                at, centre = (tuple(round(float(v), 4) for v in a) for a in (xy, self.tray_centres[k, :2]))
                raise ValueError(f"object_relocation: the reset pose of task_id {k} at xy={at} is not above tray {k} "
                                 f"(centre {centre}); allowed: target and offsets of serl.OBJECT_RELOCATION")
        low = params.target_pose[2] + params.box_low_offset[2]
        if not (low - FINGERTIP_BELOW_TCP > FLOOR_Z and low + PAD_ABOVE_TCP < FLOOR_Z + 2 * BALL_RADIUS):
            raise ValueError(f"object_relocation: the lowest TCP z={low:.4f} (target + box low) is invalid; allowed: "
                             f"{FLOOR_Z + FINGERTIP_BELOW_TCP:g} < z < {FLOOR_Z + 2 * BALL_RADIUS - PAD_ABOVE_TCP:g} "
                             f"(fingertips above the floor, pads on the ball)")

    # ------------------------------------------------------------------ reset
    def start_tray(self, qpos: jnp.ndarray) -> jnp.ndarray:
        """() int32: the tray the arm's TCP is above (a reset puts the TCP above tray `task_id`)."""
        pos, _ = fr3.tcp_fk(qpos[self.arm_qpos])
        return jnp.argmin(jnp.linalg.norm(jnp.asarray(self.tray_centres[:, :2]) - pos[:2], axis=1)).astype(jnp.int32)

    def reset_objects(self, rng: jax.Array, qpos: jnp.ndarray) -> jnp.ndarray:
        """The ball at rest in the start tray (under the TCP), +-RESET_NOISE around its centre."""
        xy = jax.random.uniform(rng, (2,), minval=-RESET_NOISE, maxval=RESET_NOISE)
        pos = jnp.asarray(self.rest_points)[self.start_tray(qpos)].at[:2].add(xy)
        return qpos.at[self.ball_qpos].set(jnp.concatenate([pos, jnp.array([1.0, 0.0, 0.0, 0.0])]))

    def carry_objects(self, rng: jax.Array, qpos: jnp.ndarray, qvel: jnp.ndarray,
                      d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """A reset-free start keeps the ball as it is in `d` (position, orientation, velocity); one that left
        both trays (on the table, on a wall) is put back into the start tray as `reset_objects` does, as a
        person would on the robot."""
        lost = ~jnp.any(self.in_tray(d.qpos[self.ball_qpos[:3]]))  # a free joint's qpos: the world position
        placed = self.reset_objects(rng, qpos)
        kept_q = qpos.at[self.ball_qpos].set(d.qpos[self.ball_qpos])
        kept_v = qvel.at[self.ball_dof].set(d.qvel[self.ball_dof])
        return jnp.where(lost, placed, kept_q), jnp.where(lost, qvel, kept_v)

    # ------------------------------------------------------------------ geometry
    def in_tray(self, ball: jnp.ndarray) -> jnp.ndarray:
        """(NUM_TRAYS,) bool: the ball's centre `ball` (3,) is over the tray's floor, below its walls' top."""
        off = jnp.abs(ball[:2] - jnp.asarray(self.tray_centres[:, :2]))
        return jnp.all(off <= jnp.asarray(TRAY_INNER_HALF), axis=1) & (ball[2] < FLOOR_Z + WALL_HEIGHT)

    def finger_gap(self, d: mjx.Data) -> jnp.ndarray:
        """() m: the fingers' summed opening (both finger joints)."""
        return jnp.sum(d.qpos[self.finger_qpos])

    def success(self, d: mjx.Data, task_id: jnp.ndarray) -> jnp.ndarray:
        """() float32 in {0, 1}: the ball in the goal tray of `task_id` (the other one), resting, fingers open."""
        ball = d.xpos[self.ball_body]
        goal = (task_id + 1) % NUM_TRAYS
        resting = jnp.linalg.norm(d.qvel[self.ball_dof[:3]]) < RESTING_SPEED
        released = self.finger_gap(d) > 2 * BALL_RADIUS + OPEN_CLEARANCE
        return (self.in_tray(ball)[goal] & resting & released).astype(jnp.float32)

    # ------------------------------------------------------------------ hooks
    def reward(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        """Success, minus `params.gripper_penalty` on a step whose gripper command took effect (SERL's
        franka_env.py:235-236: `reward -= GRIPPER_PENALTY` when `gripper_action_effective`)."""
        return {"success": self.success(d, info["task_id"]),
                "gripper_penalty": -self.params.gripper_penalty * info["gripper_toggled"]}

    def privileged(self, d: mjx.Data) -> dict[str, jnp.ndarray]:
        return {
            "ball_pos": d.xpos[self.ball_body],
            "ball_vel": d.qvel[self.ball_dof[:3]],  # linear, base frame
            "tray_centres": jnp.asarray(self.tray_centres),  # (NUM_TRAYS, 3): the floors' centres
            "finger_gap": self.finger_gap(d),
        }

    def peaks(self, d: mjx.Data, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        """`ball_lifted`: the ball's bottom above the trays' walls, which only a grasp gets it to."""
        return {"ball_lifted": d.xpos[self.ball_body][2] - BALL_RADIUS > FLOOR_Z + WALL_HEIGHT}

    def goal_distance(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        """() m: from the ball's centre to where it rests at the goal tray's centre."""
        goal = jnp.asarray(self.rest_points)[(info["task_id"] + 1) % NUM_TRAYS]
        return jnp.linalg.norm(d.xpos[self.ball_body] - goal)

    def goal_angle(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        return jnp.zeros((), jnp.float32)  # the success has no angle condition
