"""SERL's Cartesian impedance controller, in JAX, for the simulated FR3.

Owns: the controller parameters (SERL's `/update_param` fields, COMPLIANCE and PRECISION presets) and
one pure, jittable control cycle that runs on every physics substep:

    tau = J^T (-K e - D J dq) + nullspace + bias (gravity + Coriolis, compensated as the robot does)

with `e` the position error and the quaternion-vector orientation error in the base frame, each axis
clipped to its range; the equilibrium pose low-pass filtered towards the commanded one (SERL: factor
0.005 per 1 kHz cycle, scaled here to the substep); the torque rate limited (1 Nm per 1 ms) and
saturated at the FR3's torque limits. The integral terms (Ki) are kept as parameters; with SERL's
defaults they are 0 for COMPLIANCE. PRECISION's small Ki is applied to a leaky error integral.

The small matmuls and the 6x6 solve are `fr3.small_matmul`/`fr3.spd_solve`: elementwise ops only, so
the whole cycle fuses into few XLA kernels (no `dot`, no LAPACK/cuBLAS solve on every substep).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from symmgrid_mjx.robot import fr3, serl


@dataclasses.dataclass(frozen=True)
class ImpedanceParams:
    translational_stiffness: float = 2000.0
    rotational_stiffness: float = 150.0
    translational_damping: float = 89.0
    rotational_damping: float = 7.0
    translational_ki: float = 0.0
    rotational_ki: float = 0.0
    translational_clip: tuple[float, float, float] = (0.01, 0.01, 0.01)  # +x, +y, +z
    translational_clip_neg: tuple[float, float, float] = (0.01, 0.01, 0.01)
    rotational_clip: tuple[float, float, float] = (0.05, 0.05, 0.05)
    rotational_clip_neg: tuple[float, float, float] = (0.05, 0.05, 0.05)
    nullspace_stiffness: float = 0.2
    joint1_nullspace_stiffness: float = 100.0
    filter_per_ms: float = 0.005
    torque_rate_per_ms: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any((not isinstance(x, int | float)) or x < 0 for x in vals):
                raise ValueError(f"ImpedanceParams.{f.name}={v!r} is invalid; allowed: non-negative numbers")


# SERL peg-insertion COMPLIANCE and PRECISION (used during resets) parameters.
COMPLIANCE = ImpedanceParams(
    translational_clip=(0.003, 0.003, 0.01),
    translational_clip_neg=(0.003, 0.003, 0.01),
    rotational_clip=(0.02, 0.02, 0.02),
    rotational_clip_neg=(0.02, 0.02, 0.02),
)
PRECISION = ImpedanceParams(
    translational_stiffness=3000.0,
    rotational_stiffness=300.0,
    rotational_damping=9.0,
    translational_ki=0.1,
    rotational_ki=0.1,
)


@struct.dataclass
class ControllerState:
    """Per-world controller memory: filtered equilibrium pose, last torque, error integral."""

    eq_pos: jnp.ndarray  # (3,)
    eq_quat: jnp.ndarray  # (4,) xyzw
    tau: jnp.ndarray  # (7,)
    err_int: jnp.ndarray  # (6,)


def init_state(pos: jnp.ndarray, quat_xyzw: jnp.ndarray) -> ControllerState:
    return ControllerState(
        eq_pos=jnp.asarray(pos, jnp.float32),
        eq_quat=jnp.asarray(quat_xyzw, jnp.float32),
        tau=jnp.zeros(7, jnp.float32),
        err_int=jnp.zeros(6, jnp.float32),
    )


def _quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return jnp.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def _slerp_toward(q: jnp.ndarray, q_target: jnp.ndarray, alpha: float, matmul: fr3.Matmul) -> jnp.ndarray:
    """Normalised lerp with sign alignment (what SERL's Eigen slerp amounts to for small steps)."""
    q_target = jnp.where(matmul(q, q_target) < 0, -q_target, q_target)
    out = (1 - alpha) * q + alpha * q_target
    return out / jnp.sqrt(matmul(out, out))


def _nullspace_torque(jac: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """(I - J^T (J^T)^+) v with (J^T)^+ = (J J^T + 1e-6 I)^-1 J: `v`'s part that moves no task axis."""
    jjt_damping = 1e-6 * jnp.eye(6, dtype=jac.dtype)
    mm = fr3.small_matmul
    return v - mm(jac.T, fr3.spd_solve(mm(jac, jac.T) + jjt_damping, mm(jac, v)))


def control(
    p: ImpedanceParams,
    cs: ControllerState,
    target_pos: jnp.ndarray,
    target_quat: jnp.ndarray,
    q: jnp.ndarray,
    dq: jnp.ndarray,
    bias: jnp.ndarray,
    dt: float,
    q_nullspace: jnp.ndarray | None = None,
) -> tuple[jnp.ndarray, ControllerState]:
    """One control cycle: joint torques (7,) and the new controller state."""
    mm = fr3.small_matmul
    ms = dt * 1000.0
    alpha = 1.0 - (1.0 - p.filter_per_ms) ** ms
    eq_pos = (1 - alpha) * cs.eq_pos + alpha * target_pos
    eq_quat = _slerp_toward(cs.eq_quat, target_quat, alpha, mm)

    pos, rot, jac = fr3.tcp_fk_jacobian(q, mm)
    quat = serl.mat_to_quat_xyzw(rot)
    # Franka's example error: e_rot = -R * vec(q^-1 * q_d), with q_d sign-aligned to q.
    eq_q = jnp.where(mm(quat, eq_quat) < 0, -eq_quat, eq_quat)
    q_inv = quat * jnp.array([-1.0, -1.0, -1.0, 1.0])
    e_rot = -mm(rot, _quat_mul(q_inv, eq_q)[:3])
    e_pos = pos - eq_pos
    e_pos = jnp.clip(e_pos, -jnp.asarray(p.translational_clip_neg), jnp.asarray(p.translational_clip))
    e_rot = jnp.clip(e_rot, -jnp.asarray(p.rotational_clip_neg), jnp.asarray(p.rotational_clip))
    err = jnp.concatenate([e_pos, e_rot])

    kt, kr = p.translational_stiffness, p.rotational_stiffness
    stiff = jnp.array([kt, kt, kt, kr, kr, kr])
    damp = jnp.array([p.translational_damping] * 3 + [p.rotational_damping] * 3)
    ki = jnp.array([p.translational_ki] * 3 + [p.rotational_ki] * 3)
    err_int = 0.999 * cs.err_int + err * dt
    wrench = -stiff * err - damp * mm(jac, dq) - ki * err_int
    tau_task = mm(jac.T, wrench)

    q_ns = jnp.asarray(fr3.Q_HOME, q.dtype) if q_nullspace is None else q_nullspace
    k_ns = p.nullspace_stiffness
    tau_ns = _nullspace_torque(jac, k_ns * (q_ns - q) - 2.0 * jnp.sqrt(k_ns) * dq)
    k1 = p.joint1_nullspace_stiffness
    joint1 = jnp.asarray((1.0,) + (0.0,) * 6, q.dtype)  # a one-hot constant: no scatter for `.at[0].add`
    tau_ns = tau_ns + joint1 * (k1 * (q_ns[0] - q[0]) - 2.0 * jnp.sqrt(k1) * dq[0])

    tau_cmd = tau_task + tau_ns
    rate = p.torque_rate_per_ms * ms
    tau_cmd = cs.tau + jnp.clip(tau_cmd - cs.tau, -rate, rate)
    limit = jnp.asarray(fr3.TORQUE_LIMIT)
    tau_cmd = jnp.clip(tau_cmd, -limit, limit)
    new = ControllerState(eq_pos=eq_pos, eq_quat=eq_quat, tau=tau_cmd, err_int=err_int)
    # The robot compensates gravity and the controller adds Coriolis: both are in MuJoCo's bias.
    return tau_cmd + bias, new
