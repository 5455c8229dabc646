"""SERL's interface, shared by the simulation, the symmetry engine, the learner and the robot adapter.

Owns: the flattened observation layout, the per-task SERL parameters (target, reset, safety box,
action scale, cameras) and the pose math of SERL's wrappers (RelativeFrame, Quat2Euler, the step's
action-to-pose rule, the safety-box clip and the peg reward). Everything here is a pure function of
arrays in ``jax.numpy``; it works unjitted on NumPy input (the robot side) and inside jit/vmap (the
simulation). Quaternions are xyzw, Euler angles are SciPy's extrinsic ``"xyz"``: R = Rz @ Ry @ Rx.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Literal

import jax.numpy as jnp

# Flattened `state` after SERL's FlattenObservation: keys sorted alphabetically.
STATE_FIELDS: tuple[tuple[str, int], ...] = (
    ("gripper_pose", 1),
    ("tcp_force", 3),
    ("tcp_pose", 6),
    ("tcp_torque", 3),
    ("tcp_vel", 6),
)
STATE_DIM = sum(n for _, n in STATE_FIELDS)


def _slices() -> dict[str, slice]:
    out, i = {}, 0
    for name, n in STATE_FIELDS:
        out[name] = slice(i, i + n)
        i += n
    return out


STATE_SLICES: Mapping[str, slice] = _slices()
TCP_X_INDEX = STATE_SLICES["tcp_pose"].start  # relative x of the TCP in `state`
TCP_Y_INDEX = TCP_X_INDEX + 1
EGOCENTRIC_PREFIX = "wrist"  # cameras on the arm; every other camera is fixed (exocentric)
REWARD_THRESHOLD: tuple[float, ...] = (0.01, 0.01, 0.01, 0.2, 0.2, 0.2)
CONTROL_HZ = 10.0
# The gripper the robot server reports (franka_server.py `--gripper_type`); its reading is `gripper_pose`.
GRIPPERS: tuple[str, ...] = ("franka", "robotiq")
ROBOTIQ_CLOSED = 255  # a Robotiq's gPO: 0 open .. 255 closed
FRANKA_MAX_WIDTH = 0.1  # m; franka_gripper_server.py `move`: "width in [0, 0.1]m"


@dataclasses.dataclass(frozen=True)
class TaskParams:
    """One task's SERL configuration; poses are [x, y, z, rx, ry, rz] in the robot base frame."""

    name: str
    target_pose: tuple[float, ...]
    random_xy: float
    random_rz: float
    action_scale: tuple[float, float, float]
    box_low_offset: tuple[float, ...]
    box_high_offset: tuple[float, ...]
    cameras: tuple[str, ...]
    gripper_closed: bool
    num_demos: int
    reset_z_offset: float = 0.1
    reset_y_offsets: tuple[float, ...] = ()  # relocation: forward/backward reset on either tray
    gripper_penalty: float = 0.0
    max_episode_steps: int = 100
    # What `gripper_pose` reads (`gripper_reading`); the FR3 twin carries the Franka hand.
    gripper: Literal["franka", "robotiq"] = "franka"

    def __post_init__(self) -> None:
        if self.gripper not in GRIPPERS:
            raise ValueError(f"gripper={self.gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")

    @property
    def action_dim(self) -> int:
        return 6 if self.gripper_closed else 7

    @property
    def reset_pose(self) -> tuple[float, ...]:
        p = list(self.target_pose)
        p[2] += self.reset_z_offset
        if self.reset_y_offsets:
            p[1] += self.reset_y_offsets[0]
        return tuple(p)

    @property
    def box_low(self) -> tuple[float, ...]:
        return tuple(t + o for t, o in zip(self.target_pose, self.box_low_offset, strict=True))

    @property
    def box_high(self) -> tuple[float, ...]:
        return tuple(t + o for t, o in zip(self.target_pose, self.box_high_offset, strict=True))

    @property
    def egocentric_cameras(self) -> tuple[str, ...]:
        return tuple(c for c in self.cameras if c.startswith(EGOCENTRIC_PREFIX))

    @property
    def exocentric_cameras(self) -> tuple[str, ...]:
        return tuple(c for c in self.cameras if not c.startswith(EGOCENTRIC_PREFIX))


_PI6 = math.pi / 6
PEG_INSERT = TaskParams(
    name="peg_insert",
    target_pose=(0.5906, 0.0777, 0.0938, 3.1100, 0.0147, -0.0079),
    random_xy=0.05,
    random_rz=_PI6,
    action_scale=(0.02, 0.1, 1.0),
    box_low_offset=(-0.05, -0.05, 0.0, -0.01, -0.01, -_PI6),
    box_high_offset=(0.05, 0.05, 0.1, 0.01, 0.01, _PI6),
    cameras=("wrist_1", "wrist_2"),
    gripper_closed=True,
    num_demos=20,
)
CABLE_ROUTE = TaskParams(
    name="cable_route",
    target_pose=(0.4606, -0.0244, 0.0263, 3.1331, 0.0182, 1.5825),
    random_xy=0.1,
    random_rz=_PI6,
    action_scale=(0.05, 0.3, 1.0),
    box_low_offset=(-0.1, -0.1, -0.001, -0.01, -0.01, -_PI6),
    box_high_offset=(0.1, 0.1, 0.1, 0.01, 0.01, _PI6),
    cameras=("wrist_1", "wrist_2"),
    gripper_closed=True,
    num_demos=20,
)
OBJECT_RELOCATION = TaskParams(
    name="object_relocation",
    target_pose=(0.485, 0.025, 0.0476, 3.1331, 0.0182, 1.5825),
    random_xy=0.0,
    random_rz=0.0,
    action_scale=(0.05, 0.1, 1.0),
    box_low_offset=(-0.07, -0.15, -0.001, -0.01, -0.01, -_PI6),
    box_high_offset=(0.07, 0.15, 0.1, 0.01, 0.01, _PI6),
    cameras=("wrist_1", "front"),
    gripper_closed=False,
    num_demos=30,
    reset_y_offsets=(0.1, -0.1),
    gripper_penalty=0.1,
)
TASK_PARAMS: Mapping[str, TaskParams] = {
    t.name: t for t in (PEG_INSERT, CABLE_ROUTE, OBJECT_RELOCATION)
}
# Not SERL's: a simplified reach on the peg scene (fixed reset, state-only learnable) for smoke tests.
PEG_REACH = dataclasses.replace(PEG_INSERT, name="peg_reach", random_xy=0.02, random_rz=0.0, num_demos=4,
                                max_episode_steps=30)
VARIANT_PARAMS: Mapping[str, TaskParams] = {PEG_REACH.name: PEG_REACH}


def get_task_params(name: str) -> TaskParams:
    known = {**TASK_PARAMS, **VARIANT_PARAMS}
    if name not in known:
        raise ValueError(f"unknown task {name!r}; allowed: {', '.join(sorted(known))}")
    return known[name]


def gripper_reading(finger_sum: Any, gripper: str, max_width: float) -> jnp.ndarray:
    """`gripper_pose` as a SERL server with `gripper` reports it, from the fingers' summed opening (m).

    "franka": the finger-position sum in metres, as is (franka_gripper_server.py `_update_gripper`:
    `self.gripper_pos = np.sum(msg.position)` of /franka_gripper/joint_states). "robotiq": the raw `gPO`
    (robotiq_gripper_server.py `_update_gripper`: `self.gripper_pos = msg.gPO`, 0 open .. 255 closed as
    `rPR` in `_generate_gripper_command`), an integer, mapped linearly from `max_width` (fully open, 0) to
    closed (255). SERL's FrankaEnv puts either into the observation unscaled (franka_env.py `_update_currpos`).
    """
    s = jnp.asarray(finger_sum, jnp.float32)
    if gripper == "franka":
        return s
    if gripper == "robotiq":
        return jnp.clip(jnp.round(ROBOTIQ_CLOSED * (1.0 - s / max_width)), 0, ROBOTIQ_CLOSED)
    raise ValueError(f"gripper={gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")


def gripper_command_width(pos: int, gripper: str, max_width: float) -> float:
    """The summed finger opening (m) `/move_gripper` with `pos` (0..255, clipped) asks of `gripper`.

    "franka": franka_gripper_server.py `move`: `width = position / (255 * 10)` (255 is 0.1 m open),
    capped at `max_width`; "robotiq": `rPR = position` (0 open .. 255 closed), the inverse of
    `gripper_reading`'s map.
    """
    p = max(0, min(ROBOTIQ_CLOSED, int(pos)))
    if gripper == "franka":
        return min(p / (ROBOTIQ_CLOSED * 10), max_width)
    if gripper == "robotiq":
        return max_width * (1.0 - p / ROBOTIQ_CLOSED)
    raise ValueError(f"gripper={gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")


def check_gripper_reading(value: float, gripper: str) -> None:
    """ValueError (one line) if a server's gripper reading cannot come from `gripper` (a Robotiq's
    0..255 read as Franka metres, or a negative or over-range value)."""
    if gripper not in GRIPPERS:
        raise ValueError(f"gripper={gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")
    hi = FRANKA_MAX_WIDTH if gripper == "franka" else float(ROBOTIQ_CLOSED)
    if not 0.0 <= value <= hi:
        unit = "m (finger-position sum)" if gripper == "franka" else "(Robotiq gPO)"
        raise ValueError(f"gripper reading {value!r} is outside the {gripper} gripper's range 0..{hi:g} {unit}; "
                         f"allowed grippers: {', '.join(GRIPPERS)} (TaskParams.gripper)")


# ----------------------------------------------------------------------------------------------
# Rotation helpers (jnp; batched over leading axes where noted).


def quat_xyzw_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    q = jnp.asarray(q)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def mat_to_quat_xyzw(m: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix to a unit quaternion (xyzw, w >= 0), branch-free for jit."""
    m = jnp.asarray(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate solutions; pick the numerically largest pivot.
    cands = jnp.stack(
        [
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                       m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1),
            jnp.stack([1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                       m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
            jnp.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                       m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            jnp.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                       1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]], -1),
        ],
        -2,
    )
    piv = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    idx = jnp.argmax(piv, axis=-1)
    q = jnp.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., 3:4] < 0, -1.0, 1.0)


def euler_xyz_to_mat(e: jnp.ndarray) -> jnp.ndarray:
    """SciPy's extrinsic "xyz": rotate about base x, then base y, then base z."""
    e = jnp.asarray(e)
    cx, cy, cz = jnp.cos(e[..., 0]), jnp.cos(e[..., 1]), jnp.cos(e[..., 2])
    sx, sy, sz = jnp.sin(e[..., 0]), jnp.sin(e[..., 1]), jnp.sin(e[..., 2])
    return jnp.stack(
        [
            jnp.stack([cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz], -1),
            jnp.stack([cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz], -1),
            jnp.stack([-sy, sx * cy, cx * cy], -1),
        ],
        -2,
    )


def mat_to_euler_xyz(m: jnp.ndarray) -> jnp.ndarray:
    m = jnp.asarray(m)
    ry = jnp.arcsin(jnp.clip(-m[..., 2, 0], -1.0, 1.0))
    rx = jnp.arctan2(m[..., 2, 1], m[..., 2, 2])
    rz = jnp.arctan2(m[..., 1, 0], m[..., 0, 0])
    return jnp.stack([rx, ry, rz], -1)


def quat_to_euler_xyz(q: jnp.ndarray) -> jnp.ndarray:
    return mat_to_euler_xyz(quat_xyzw_to_mat(q))


def euler_xyz_to_quat(e: jnp.ndarray) -> jnp.ndarray:
    return mat_to_quat_xyzw(euler_xyz_to_mat(e))


def quat_wxyz_to_xyzw(q: jnp.ndarray) -> jnp.ndarray:
    """MuJoCo's wxyz to SERL's xyzw."""
    return jnp.concatenate([q[..., 1:], q[..., :1]], -1)


def pose6_to_pose7(pose6: jnp.ndarray) -> jnp.ndarray:
    pose6 = jnp.asarray(pose6)
    return jnp.concatenate([pose6[..., :3], euler_xyz_to_quat(pose6[..., 3:6])], -1)


def skew(v: jnp.ndarray) -> jnp.ndarray:
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -v[..., 2], v[..., 1]], -1),
            jnp.stack([v[..., 2], z, -v[..., 0]], -1),
            jnp.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def serl_adjoint(pose7: jnp.ndarray) -> jnp.ndarray:
    """SERL's `construct_adjoint_matrix`: [[R, 0], [skew(p) R, R]] (its block placement, kept as is)."""
    pose7 = jnp.asarray(pose7)
    rot = quat_xyzw_to_mat(pose7[..., 3:7])
    zeros = jnp.zeros_like(rot)
    top = jnp.concatenate([rot, zeros], -1)
    bottom = jnp.concatenate([skew(pose7[..., :3]) @ rot, rot], -1)
    return jnp.concatenate([top, bottom], -2)


def serl_adjoint_inv(pose7: jnp.ndarray) -> jnp.ndarray:
    """Closed-form inverse of `serl_adjoint`: [[R^T, 0], [-R^T skew(p), R^T]]."""
    pose7 = jnp.asarray(pose7)
    rt = jnp.swapaxes(quat_xyzw_to_mat(pose7[..., 3:7]), -1, -2)
    zeros = jnp.zeros_like(rt)
    top = jnp.concatenate([rt, zeros], -1)
    bottom = jnp.concatenate([-rt @ skew(pose7[..., :3]), rt], -1)
    return jnp.concatenate([top, bottom], -2)


# ----------------------------------------------------------------------------------------------
# The wrapper stack: GripperClose -> RelativeFrame -> Quat2Euler -> Flatten.


def relative_pose6(tcp_pose7: jnp.ndarray, reset_pose7: jnp.ndarray) -> jnp.ndarray:
    """RelativeFrame + Quat2Euler: inv(T_reset) @ T as xyz + euler "xyz".

    SERL inverts the 4x4 with `np.linalg.inv`; here the rigid inverse [R^T, -R^T p] (the same
    transform, and no LU solve on the device).
    """
    reset_pose7, tcp_pose7 = jnp.asarray(reset_pose7), jnp.asarray(tcp_pose7)
    rt = jnp.swapaxes(quat_xyzw_to_mat(reset_pose7[..., 3:7]), -1, -2)
    pos = (rt @ (tcp_pose7[..., :3] - reset_pose7[..., :3])[..., None])[..., 0]
    rot = rt @ quat_xyzw_to_mat(tcp_pose7[..., 3:7])
    return jnp.concatenate([pos, mat_to_euler_xyz(rot)], -1)


def flat_state(
    tcp_pose7: jnp.ndarray,
    tcp_vel6: jnp.ndarray,
    tcp_force: jnp.ndarray,
    tcp_torque: jnp.ndarray,
    gripper_pose: jnp.ndarray,
    reset_pose7: jnp.ndarray,
) -> jnp.ndarray:
    """The (19,) `state` the policy sees, from base-frame robot readings (as /getstate gives them)."""
    vel = (serl_adjoint_inv(tcp_pose7) @ jnp.asarray(tcp_vel6)[..., None])[..., 0]
    parts = {
        "gripper_pose": jnp.reshape(jnp.asarray(gripper_pose), jnp.shape(tcp_force)[:-1] + (1,)),
        "tcp_force": jnp.asarray(tcp_force),
        "tcp_pose": relative_pose6(tcp_pose7, reset_pose7),
        "tcp_torque": jnp.asarray(tcp_torque),
        "tcp_vel": vel,
    }
    return jnp.concatenate([parts[k].astype(jnp.float32) for k, _ in STATE_FIELDS], -1)


def clip_safety_box(pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """SERL's `clip_safety_box`: xyz clipped; |rx| clipped with its sign restored; ry, rz clipped."""
    low, high = jnp.asarray(task.box_low), jnp.asarray(task.box_high)
    xyz = jnp.clip(pose7[..., :3], low[:3], high[:3])
    e = quat_to_euler_xyz(pose7[..., 3:7])
    sign = jnp.sign(e[..., 0])
    rx = sign * jnp.clip(jnp.abs(e[..., 0]), low[3], high[3])
    ryz = jnp.clip(e[..., 1:], low[4:], high[4:])
    return jnp.concatenate([xyz, euler_xyz_to_quat(jnp.concatenate([rx[..., None], ryz], -1))], -1)


def commanded_pose(action: jnp.ndarray, tcp_pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """The pose sent with `/pose` for a policy action (in the EE frame, through RelativeFrame).

    GripperClose pads a 6-D action; RelativeFrame maps its 6 motion dims to the base frame with the
    adjoint of the current pose; FrankaEnv.step clips to [-1, 1], adds `a[:3] * scale[0]` to xyz, and
    left-multiplies `euler(a[3:6] * scale[1])` onto the current rotation; the result is box-clipped.
    """
    a6 = jnp.asarray(action)[..., :6]
    a6 = (serl_adjoint(tcp_pose7) @ a6[..., None])[..., 0]
    a6 = jnp.clip(a6, -1.0, 1.0)
    xyz = tcp_pose7[..., :3] + a6[..., :3] * task.action_scale[0]
    rot = euler_xyz_to_mat(a6[..., 3:6] * task.action_scale[1]) @ quat_xyzw_to_mat(tcp_pose7[..., 3:7])
    return clip_safety_box(jnp.concatenate([xyz, mat_to_quat_xyzw(rot)], -1), task)


def gripper_command(action: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """-1 close, +1 open, 0 hold (binary gripper with SERL's +-0.5 thresholds)."""
    if task.gripper_closed:
        return jnp.zeros(jnp.shape(action)[:-1], jnp.int32)
    g = jnp.clip(jnp.asarray(action)[..., 6], -1.0, 1.0) * task.action_scale[2]
    return jnp.where(g <= -0.5, -1, jnp.where(g >= 0.5, 1, 0)).astype(jnp.int32)


def pose_error(tcp_pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """(..., 6) what SERL's pose reward thresholds: |[xyz, |euler|] - target| (m, rad; base frame)."""
    e = jnp.abs(quat_to_euler_xyz(tcp_pose7[..., 3:7]))
    pose6 = jnp.concatenate([tcp_pose7[..., :3], e], -1)
    return jnp.abs(pose6 - jnp.asarray(task.target_pose, pose6.dtype))


def pose_reward(tcp_pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """SERL's sparse pose reward: `pose_error` < threshold elementwise."""
    ok = jnp.all(pose_error(tcp_pose7, task) < jnp.asarray(REWARD_THRESHOLD), -1)
    return ok.astype(jnp.float32)
