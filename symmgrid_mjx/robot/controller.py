"""SERL's Cartesian impedance controller, in JAX, for the simulated FR3.

Owns: the controller parameters (SERL's `/update_param` fields, COMPLIANCE and PRECISION presets), the
per-world controller memory (`ControllerState`) and one pure, jittable control cycle that runs on every
physics substep (the parameters' SERL names and ranges: `robot.update_param`). It transcribes `update()` of
serl_franka_controllers' `src/cartesian_impedance_controller.cpp` (cited below as `cpp:LINE`; `h:LINE` is
`include/serl_franka_controllers/cartesian_impedance_controller.h`,
`pinv.h:LINE` is `pseudo_inversion.h`, `cfg:LINE` is `cfg/compliance_param.cfg`):

    tau_d = J^T (-K e - D J dq - Ki e_i) + N(J) (k_ns qe - 2 sqrt(k_ns) dqe) + coriolis     (cpp:185-200)

with `e` the clipped position and quaternion-vector orientation errors in the base frame (cpp:154-171),
`e_i` their clipped running sum (cpp:173-174), `qe`, `dqe` the nullspace errors towards the joints at
controller start with joint 1's scaled by its own stiffness (cpp:191-194), `N(J) = I - J^T pinv(J^T)` with
SERL's damped pseudo-inverse (pinv.h:16-28), the torque rate limited against the robot's last desired
torque `tau_J_d` (cpp:202, 233-243); then K, D, Ki, the nullspace stiffnesses and the equilibrium pose
move towards their targets by `filter_params` (cpp:210-220). The robot adds gravity itself; here the
returned torque is `tau_d + gravity`, clipped at the FR3's joint torque limits (the actuator's range:
the .cpp does not clip; a real FR3 faults instead).

Any substep `dt`: SERL's per-1 kHz-cycle quantities scale to `ms = dt / 1 ms` cycles: the filter factor
to `1 - (1 - f)^ms` (exact for a target held over the substep), the rate limit to `ms` Nm, the integral
to `ms` times the error. At `dt = 1 ms` this is SERL's cycle exactly.

The small matmuls and the 6x6 solve are `fr3.small_matmul`/`fr3.spd_solve`: elementwise ops only, so
the whole cycle fuses into few XLA kernels (no `dot`, no SVD/LAPACK/cuBLAS call on every substep). The
damped SVD pseudo-inverse needs no SVD: with J^T = U S V^T, `V diag(s / (s^2 + l^2)) U^T` is exactly
`(J J^T + l^2 I)^-1 J`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from symmgrid_mjx.robot import fr3, serl

PINV_DAMPING = 0.2  # pinv.h:17 `lambda_ = damped ? 0.2 : 0.0` (called with damped=true, cpp:183)
ERROR_I_CLIP_TRANSLATION = 0.1  # cpp:173 `cwiseMax(-0.1).cwiseMin(0.1)`
ERROR_I_CLIP_ROTATION = 0.3  # cpp:174 `cwiseMax(-0.3).cwiseMin(0.3)`


@dataclasses.dataclass(frozen=True)
class ImpedanceParams:
    """The targets of SERL's dynamic_reconfigure parameters (defaults: cfg:8-27), plus its constants."""

    translational_stiffness: float = 2000.0  # cfg:8
    rotational_stiffness: float = 150.0  # cfg:10
    translational_damping: float = 89.0  # cfg:9
    rotational_damping: float = 7.0  # cfg:11
    translational_ki: float = 0.0  # cfg:26
    rotational_ki: float = 0.0  # cfg:27
    translational_clip: tuple[float, float, float] = (0.01, 0.01, 0.01)  # +x, +y, +z (cfg:17-19)
    translational_clip_neg: tuple[float, float, float] = (0.01, 0.01, 0.01)  # cfg:14-16
    rotational_clip: tuple[float, float, float] = (0.05, 0.05, 0.05)  # cfg:23-25
    rotational_clip_neg: tuple[float, float, float] = (0.05, 0.05, 0.05)  # cfg:20-22
    nullspace_stiffness: float = 0.2  # cfg:12
    joint1_nullspace_stiffness: float = 100.0  # cfg:13
    filter_per_ms: float = 0.005  # h:47 `filter_params_{0.005}`, per 1 kHz cycle
    torque_rate_per_ms: float = 1.0  # h:52 `delta_tau_max_{1.0}` Nm per 1 kHz cycle

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any((not isinstance(x, int | float)) or x < 0 for x in vals):
                raise ValueError(f"ImpedanceParams.{f.name}={v!r} is invalid; allowed: non-negative numbers")

    def gains(self) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """Diagonals (6,) of SERL's Cartesian stiffness, damping and Ki targets (cpp:248-272)."""
        def diag(t: float, r: float) -> jnp.ndarray:
            return jnp.array([t, t, t, r, r, r], jnp.float32)

        return (diag(self.translational_stiffness, self.rotational_stiffness),
                diag(self.translational_damping, self.rotational_damping),
                diag(self.translational_ki, self.rotational_ki))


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
    """Per-world controller memory: what SERL's controller object carries from one cycle to the next.

    The filtered gains are diagonals (SERL's 6x6 matrices are diagonal: cpp:107-108, 248-272)."""

    eq_pos: jnp.ndarray  # (3,) position_d_, filtered equilibrium position
    eq_quat: jnp.ndarray  # (4,) xyzw orientation_d_, filtered equilibrium orientation
    tau: jnp.ndarray  # (7,) tau_J_d: the last desired torque (gravity excluded, Coriolis included)
    err_int: jnp.ndarray  # (6,) error_i, the clipped error sum (in 1 kHz cycles)
    stiffness: jnp.ndarray  # (6,) cartesian_stiffness_
    damping: jnp.ndarray  # (6,) cartesian_damping_
    ki: jnp.ndarray  # (6,) Ki_
    nullspace_stiffness: jnp.ndarray  # () nullspace_stiffness_
    joint1_nullspace_stiffness: jnp.ndarray  # () joint1_nullspace_stiffness_
    q_nullspace: jnp.ndarray  # (7,) q_d_nullspace_: the joints at controller start (cpp:131)


def init_state(pos: jnp.ndarray, quat_xyzw: jnp.ndarray, q: jnp.ndarray, params: ImpedanceParams) -> ControllerState:
    """The state of a controller started at TCP pose (`pos`, `quat_xyzw`) and joints `q` (SERL's
    `starting()`, cpp:113-132: equilibrium = current pose, nullspace target = current joints), with its
    gains settled at `params` (a controller that has run with them; a freshly launched SERL controller
    instead ramps K and D up from 0, cpp:107-108, over ~1 s) and no desired torque or error sum yet."""
    k, d, ki = params.gains()
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return ControllerState(
        eq_pos=f32(pos),
        eq_quat=f32(quat_xyzw),
        tau=jnp.zeros(7, jnp.float32),
        err_int=jnp.zeros(6, jnp.float32),
        stiffness=k,
        damping=d,
        ki=ki,
        nullspace_stiffness=f32(params.nullspace_stiffness),
        joint1_nullspace_stiffness=f32(params.joint1_nullspace_stiffness),
        q_nullspace=f32(q),
    )


def new_pose(cs: ControllerState) -> ControllerState:
    """A new equilibrium pose message arrived: SERL zeroes the error sum (cpp:278)."""
    return cs.replace(err_int=jnp.zeros_like(cs.err_int))


def subtree_gravity(axis: jnp.ndarray, anchor: jnp.ndarray, subtree_com: jnp.ndarray, subtree_mass: jnp.ndarray,
                    gravity: jnp.ndarray) -> jnp.ndarray:
    """(n,) joint torques that hold n hinge joints' subtrees against `gravity` (3,): the gravity part of
    MuJoCo's `qfrc_bias` (what the FR3 compensates itself). Per joint: its world `axis` (n, 3),
    `anchor` (n, 3), subtree centre of mass (n, 3) and mass (n,). Operators and indexing only: works
    on JAX and NumPy arrays alike."""
    lev = subtree_com - anchor
    f = -subtree_mass[:, None] * gravity[None, :]  # the force holding the subtree up
    a = axis
    return (a[:, 0] * (lev[:, 1] * f[:, 2] - lev[:, 2] * f[:, 1])  # axis . (lever x f)
            + a[:, 1] * (lev[:, 2] * f[:, 0] - lev[:, 0] * f[:, 2])
            + a[:, 2] * (lev[:, 0] * f[:, 1] - lev[:, 1] * f[:, 0]))


def _quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return jnp.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def _slerp(q0: jnp.ndarray, q1: jnp.ndarray, t: float, mm: fr3.Matmul) -> jnp.ndarray:
    """Eigen's `q0.slerp(t, q1)` (shortest arc; cpp:219). The angle comes from atan2 of the chord
    lengths (well conditioned in float32, unlike Eigen's acos of the dot); below 1e-6 rad, Eigen's
    linear fallback. Renormalised (float32 drift over many cycles; a no-op in exact arithmetic)."""
    q1 = jnp.where(mm(q0, q1) < 0, -q1, q1)
    dm, dp = q0 - q1, q0 + q1
    theta = 2.0 * jnp.arctan2(jnp.sqrt(mm(dm, dm)), jnp.sqrt(mm(dp, dp)))
    small = theta < 1e-6
    sin_theta = jnp.where(small, 1.0, jnp.sin(theta))
    s0 = jnp.where(small, 1.0 - t, jnp.sin((1.0 - t) * theta) / sin_theta)
    s1 = jnp.where(small, t, jnp.sin(t * theta) / sin_theta)
    out = s0 * q0 + s1 * q1
    return out / jnp.sqrt(mm(out, out))


def _nullspace_project(jac: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """(I - J^T pinv(J^T)) v (cpp:195-196) with SERL's damped pinv(J^T) = (J J^T + 0.2^2 I)^-1 J."""
    mm = fr3.small_matmul
    damping = PINV_DAMPING**2 * jnp.eye(6, dtype=jac.dtype)
    return v - mm(jac.T, fr3.spd_solve(mm(jac, jac.T) + damping, mm(jac, v)))


def control(
    p: ImpedanceParams,
    cs: ControllerState,
    target_pos: jnp.ndarray,
    target_quat: jnp.ndarray,
    q: jnp.ndarray,
    dq: jnp.ndarray,
    bias: jnp.ndarray,
    dt: float,
    gravity: jnp.ndarray,
) -> tuple[jnp.ndarray, ControllerState]:
    """One control cycle of `dt` seconds: joint torques (7,) to apply and the new controller state.

    `bias`: gravity + Coriolis (MuJoCo's `qfrc_bias`); `gravity`: its gravity part (`subtree_gravity`).
    The targets (`target_*`, `p`) are what SERL's callbacks set (cpp:245-285); `cs` holds the rest."""
    mm = fr3.small_matmul
    ms = dt * 1000.0  # SERL cycles (1 kHz) in this one
    pos, rot, jac = fr3.tcp_fk_jacobian(q, mm)
    quat = serl.mat_to_quat_xyzw(rot)

    # Errors (cpp:154-171): translation clipped; orientation = vec(q^-1 q_d) with q sign-aligned to q_d,
    # to the base frame by -R, clipped.
    e_pos = jnp.clip(pos - cs.eq_pos, -jnp.asarray(p.translational_clip_neg), jnp.asarray(p.translational_clip))
    quat = jnp.where(mm(cs.eq_quat, quat) < 0, -quat, quat)
    q_inv = quat * jnp.array([-1.0, -1.0, -1.0, 1.0])
    e_rot = -mm(rot, _quat_mul(q_inv, cs.eq_quat)[:3])
    e_rot = jnp.clip(e_rot, -jnp.asarray(p.rotational_clip_neg), jnp.asarray(p.rotational_clip))
    err = jnp.concatenate([e_pos, e_rot])
    # Error sum, clipped (cpp:173-174): `ms` cycles' worth.
    i_clip = jnp.array([ERROR_I_CLIP_TRANSLATION] * 3 + [ERROR_I_CLIP_ROTATION] * 3, err.dtype)
    err_int = jnp.clip(cs.err_int + ms * err, -i_clip, i_clip)

    # Task torque with the filtered gains (cpp:185-186).
    tau_task = mm(jac.T, -cs.stiffness * err - cs.damping * mm(jac, dq) - cs.ki * err_int)
    # Nullspace (cpp:191-198): qe = q_d - q and dqe = dq, joint 1's scaled by k1 and 2 sqrt(k1); all
    # by k_ns and 2 sqrt(k_ns); projected.
    k_ns, k1 = cs.nullspace_stiffness, cs.joint1_nullspace_stiffness
    joint1 = jnp.asarray((1.0,) + (0.0,) * 6, q.dtype)  # one-hot constant: no scatter for `.at[0].mul`
    qe = (cs.q_nullspace - q) * (1.0 + joint1 * (k1 - 1.0))
    dqe = dq * (1.0 + joint1 * (2.0 * jnp.sqrt(k1) - 1.0))
    tau_ns = _nullspace_project(jac, k_ns * qe - 2.0 * jnp.sqrt(k_ns) * dqe)

    # Desired torque with Coriolis (cpp:200), rate limited against tau_J_d (cpp:202, 233-243).
    tau_d = tau_task + tau_ns + (bias - gravity)
    rate = p.torque_rate_per_ms * ms
    tau_d = cs.tau + jnp.clip(tau_d - cs.tau, -rate, rate)

    # Filter every target after the command, as SERL does (cpp:210-220).
    alpha = 1.0 - (1.0 - p.filter_per_ms) ** ms

    def towards(x: jnp.ndarray, target: jnp.ndarray | float) -> jnp.ndarray:
        return alpha * jnp.asarray(target, jnp.float32) + (1.0 - alpha) * x

    k_t, d_t, ki_t = p.gains()
    new = ControllerState(
        eq_pos=towards(cs.eq_pos, target_pos),
        eq_quat=_slerp(cs.eq_quat, target_quat, alpha, mm),
        tau=tau_d,
        err_int=err_int,
        stiffness=towards(cs.stiffness, k_t),
        damping=towards(cs.damping, d_t),
        ki=towards(cs.ki, ki_t),
        nullspace_stiffness=towards(cs.nullspace_stiffness, p.nullspace_stiffness),
        joint1_nullspace_stiffness=towards(cs.joint1_nullspace_stiffness, p.joint1_nullspace_stiffness),
        q_nullspace=cs.q_nullspace,
    )
    limit = jnp.asarray(fr3.TORQUE_LIMIT, tau_d.dtype)
    return jnp.clip(tau_d + gravity, -limit, limit), new
