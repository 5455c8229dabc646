"""The FR3 digital twin's model side: assets, kinematic constants, analytic FK/Jacobian and IK.

Owns: locating `assets/` (checkout or installed wheel), compiling a task scene with its held tool,
the FR3's modified-DH table (the same numbers `assets/fr3.xml` is built from), forward kinematics
and the geometric Jacobian of the TCP in `jax.numpy`, and a damped-least-squares IK used at reset.
All kinematics functions are pure and jittable (single arm; vmap for batches).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Modified (Craig) DH: a, d, alpha per joint; flange offset d = 0.107 (see assets/fr3.xml).
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2)
FLANGE_D = 0.107
HAND_YAW = -math.pi / 4
TCP_OFFSET = 0.1034
Q_HOME = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
Q_LOW = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)
Q_HIGH = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)
TORQUE_LIMIT = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_MAX = 0.04  # per finger; opening 0..0.08 m
ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))


def asset_dir() -> Path:
    """`assets/` from an installed wheel (symmgrid_mjx/assets) or from the checkout."""
    try:
        packaged = Path(str(importlib.resources.files("symmgrid_mjx.assets")))
        if (packaged / "fr3.xml").is_file():
            return packaged
    except ModuleNotFoundError:
        pass
    here = Path(__file__).resolve().parents[2] / "assets"
    if (here / "fr3.xml").is_file():
        return here
    raise FileNotFoundError(f"symmgrid_mjx assets not found (looked in the package and in {here})")


def compile_scene(scene: str, tool: str | None = None) -> mujoco.MjModel:
    """Compile `assets/<scene>.xml`, attaching `assets/<tool>.xml`'s first body at the `tcp` site."""
    root = asset_dir()
    path = root / f"{scene}.xml"
    if not path.is_file():
        raise FileNotFoundError(f"scene {scene!r} not found at {path}")
    spec = mujoco.MjSpec.from_file(str(path))
    if tool is not None:
        tspec = mujoco.MjSpec.from_file(str(root / f"{tool}.xml"))
        body = tspec.worldbody.first_body()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            spec.site("tcp").attach_body(body, "tool/", "")
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class ModelIds:
    """Indices cached as NumPy/ints once per compiled model."""

    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    finger_qpos: np.ndarray
    gripper_actuator: int
    tcp_site: int
    flange_site: int
    hand_body: int
    force_adr: int
    torque_adr: int
    hand_subtree_mass: float
    hand_subtree_com_local: np.ndarray  # in the flange (hand) frame, fingers closed

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> ModelIds:
        jnt = [m.joint(n) for n in ARM_JOINTS]
        fingers = [m.joint("fr3_finger_joint1"), m.joint("fr3_finger_joint2")]
        hand = m.body("fr3_hand").id
        d = mujoco.MjData(m)
        d.qpos[[int(j.qposadr[0]) for j in jnt]] = Q_HOME
        mujoco.mj_forward(m, d)
        com_local = d.xmat[hand].reshape(3, 3).T @ (d.subtree_com[hand] - d.xpos[hand])
        return cls(
            arm_qpos=np.array([int(j.qposadr[0]) for j in jnt]),
            arm_dof=np.array([int(j.dofadr[0]) for j in jnt]),
            finger_qpos=np.array([int(j.qposadr[0]) for j in fingers]),
            gripper_actuator=m.actuator("fr3_gripper").id,
            tcp_site=m.site("tcp").id,
            flange_site=m.site("flange").id,
            hand_body=hand,
            force_adr=int(m.sensor("flange_force").adr[0]),
            torque_adr=int(m.sensor("flange_torque").adr[0]),
            hand_subtree_mass=float(m.body_subtreemass[hand]),
            hand_subtree_com_local=com_local,
        )


def _dh(a: float, d: float, alpha: float, theta: jnp.ndarray) -> jnp.ndarray:
    ca, sa = math.cos(alpha), math.sin(alpha)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(theta), jnp.ones_like(theta)
    return jnp.stack(
        [
            jnp.stack([ct, -st, z, a * o], -1),
            jnp.stack([st * ca, ct * ca, -sa * o, -d * sa * o], -1),
            jnp.stack([st * sa, ct * sa, ca * o, d * ca * o], -1),
            jnp.stack([z, z, z, o], -1),
        ],
        -2,
    )


def _tcp_local() -> jnp.ndarray:
    c, s = math.cos(HAND_YAW), math.sin(HAND_YAW)
    return jnp.array(
        [[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, FLANGE_D + TCP_OFFSET], [0, 0, 0, 1]], jnp.float32
    )


def joint_frames(q: jnp.ndarray) -> jnp.ndarray:
    """(8, 4, 4): the 7 joint frames and the TCP frame in the base frame (modified DH)."""
    t = jnp.eye(4, dtype=q.dtype)
    frames = []
    for i in range(7):
        t = t @ _dh(DH_A[i], DH_D[i], DH_ALPHA[i], q[i])
        frames.append(t)
    frames.append(t @ _tcp_local().astype(q.dtype))
    return jnp.stack(frames)


def tcp_fk(q: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """TCP position (3,) and rotation (3, 3) in the base frame."""
    f = joint_frames(q)[-1]
    return f[:3, 3], f[:3, :3]


def tcp_jacobian(q: jnp.ndarray) -> jnp.ndarray:
    """(6, 7) geometric Jacobian [v; w] of the TCP in the base frame."""
    f = joint_frames(q)
    p = f[-1, :3, 3]
    z = f[:7, :3, 2]
    o = f[:7, :3, 3]
    jv = jnp.cross(z, p[None] - o)
    return jnp.concatenate([jv.T, z.T], 0)


def rot_error(r: jnp.ndarray, r_des: jnp.ndarray) -> jnp.ndarray:
    """Rotation-vector-like error (3,) with r_des = exp(e) r, small-angle exact (skew part)."""
    m = r_des @ r.T
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def ik(
    pos: jnp.ndarray, rot: jnp.ndarray, q0: jnp.ndarray | None = None, iters: int = 60, damping: float = 1e-5
) -> jnp.ndarray:
    """Damped least squares IK for the TCP, with a pull towards `q0` in the nullspace; jittable."""
    q0 = jnp.asarray(Q_HOME, jnp.float32) if q0 is None else q0
    lo, hi = jnp.asarray(Q_LOW), jnp.asarray(Q_HIGH)

    def body(q, _):
        p, r = tcp_fk(q)
        err = jnp.concatenate([pos - p, rot_error(r, rot)])
        j = tcp_jacobian(q)
        jjt = j @ j.T + damping * jnp.eye(6)
        jpinv = j.T @ jnp.linalg.solve(jjt, jnp.eye(6))
        dq = jpinv @ err + 0.05 * (jnp.eye(7) - jpinv @ j) @ (q0 - q)
        return jnp.clip(q + jnp.clip(dq, -0.5, 0.5), lo, hi), None

    q, _ = jax.lax.scan(body, q0, None, length=iters)
    return q
