"""The FR3's kinematics, shared by the simulation and the robot adapter (no MuJoCo here).

Owns: the FR3's modified-DH table (the same numbers `assets/fr3.xml` is built from), forward kinematics
and the geometric Jacobian of the TCP in `jax.numpy`, a damped-least-squares IK used at reset, and
the small fixed-size linear algebra the kinematics and the controller share (`small_matmul`,
`spd_solve`: elementwise ops only, so XLA fuses them; no `dot`, LAPACK or cuBLAS call).
All kinematics and linear-algebra functions are pure and jittable (single arm; vmap for batches).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx.robot import serl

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
Matmul = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]


# ---------------------------------------------------------------- small fixed-size linear algebra
# Used on every physics substep for thousands of worlds: a `dot` or a LAPACK/cuBLAS solve on a 6x6
# is its own GPU kernel per call (plus a launch gap), and so may be a small `reduce` (XLA's GPU
# backend can emit one as a reduction kernel); these trace to elementwise ops, which XLA fuses with
# their neighbours.
def small_matmul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """`a @ b` (`jnp.matmul`'s semantics) for tiny 1-D/2-D operands: the sum over the contracted index
    unrolled in Python (elementwise multiply-adds only, no `dot` and no reduce)."""
    if a.ndim > 2 or b.ndim > 2:
        raise ValueError(f"small_matmul: operands of rank {a.ndim} and {b.ndim}; allowed: 1 or 2 (vmap for batches)")
    a2 = a[None] if a.ndim == 1 else a  # (m, k)
    b2 = b[:, None] if b.ndim == 1 else b  # (k, n)
    out = sum(a2[:, k, None] * b2[None, k, :] for k in range(a2.shape[1]))
    return out.reshape(a.shape[:-1] + b.shape[1:])


def spd_solve(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """`a^-1 b` for a small symmetric positive-definite `a` (n, n) and `b` (n,) or (n, m).

    LDL^T without pivoting, unrolled over the fixed n in Python: Gaussian elimination of [a | b]
    row-vectorised (its multipliers are L, its pivots D, the rows left are D L^T and L^-1 b), then
    back substitution. Only elementwise ops and sums over n, which XLA fuses: no LAPACK/cuBLAS call.
    `a` must be SPD (e.g. J J^T + damping I: no pivoting needed). Pivots are floored at eps^2 *
    max(diag a), so a matrix that is singular to float32 rounding gives large but finite values (as an
    LU solve does), never inf or NaN; for any other SPD `a` the floor is inactive.
    """
    n = a.shape[-1]
    if a.shape != (n, n) or b.shape[0] != n or b.ndim > 2:
        raise ValueError(f"spd_solve: a {a.shape}, b {b.shape}; allowed: a (n, n), b (n,) or (n, m)")
    floor = jnp.finfo(a.dtype).eps ** 2 * jnp.max(jnp.diagonal(a))
    m = jnp.concatenate([a, b.reshape(n, -1)], 1)
    below = np.tri(n, k=-1, dtype=np.float32)  # below[:, k]: the rows that pivot k eliminates from
    piv = []
    for k in range(n):
        piv.append(jnp.maximum(m[k, k], floor))
        m = m - (below[:, k] * m[:, k] / piv[k])[:, None] * m[k][None]
    x: dict[int, jnp.ndarray] = {}  # D L^T x = L^-1 b, bottom row first
    for i in reversed(range(n)):
        x[i] = (m[i, n:] - sum(m[i, k] * x[k] for k in range(i + 1, n))) / piv[i]
    return jnp.stack([x[i] for i in range(n)]).reshape(b.shape)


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


def joint_frames(q: jnp.ndarray, matmul: Matmul = small_matmul) -> jnp.ndarray:
    """(8, 4, 4): the 7 joint frames and the TCP frame in the base frame (modified DH).

    `matmul=jnp.matmul` is the pre-`small_matmul` formulation (the controller's same-run baseline)."""
    t = jnp.eye(4, dtype=q.dtype)
    frames = []
    for i in range(7):
        t = matmul(t, _dh(DH_A[i], DH_D[i], DH_ALPHA[i], q[i]))
        frames.append(t)
    frames.append(matmul(t, _tcp_local().astype(q.dtype)))
    return jnp.stack(frames)


def tcp_fk(q: jnp.ndarray, matmul: Matmul = small_matmul) -> tuple[jnp.ndarray, jnp.ndarray]:
    """TCP position (3,) and rotation (3, 3) in the base frame."""
    f = joint_frames(q, matmul)[-1]
    return f[:3, 3], f[:3, :3]


def tcp_fk_jacobian(q: jnp.ndarray, matmul: Matmul = small_matmul) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """TCP position (3,), rotation (3, 3) and (6, 7) geometric Jacobian [v; w], all in the base frame,
    from one pass over the joint frames (what the controller and the IK need on every cycle)."""
    f = joint_frames(q, matmul)
    p = f[-1, :3, 3]
    z = f[:7, :3, 2]
    o = f[:7, :3, 3]
    jv = jnp.cross(z, p[None] - o)
    return p, f[-1, :3, :3], jnp.concatenate([jv.T, z.T], 0)


def tcp_jacobian(q: jnp.ndarray, matmul: Matmul = small_matmul) -> jnp.ndarray:
    """(6, 7) geometric Jacobian [v; w] of the TCP in the base frame."""
    return tcp_fk_jacobian(q, matmul)[2]


def rot_error(r: jnp.ndarray, r_des: jnp.ndarray) -> jnp.ndarray:
    """Rotation-vector-like error (3,) with r_des = exp(e) r, small-angle exact (skew part)."""
    m = small_matmul(r_des, r.T)
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def ik(
    pos: jnp.ndarray, rot: jnp.ndarray, q0: jnp.ndarray | None = None, iters: int = 60, damping: float = 1e-5
) -> jnp.ndarray:
    """Damped least squares IK for the TCP, with a pull towards `q0` in the nullspace; jittable."""
    q0 = jnp.asarray(Q_HOME, jnp.float32) if q0 is None else q0
    lo, hi = jnp.asarray(Q_LOW), jnp.asarray(Q_HIGH)

    def body(q, _):
        p, r, j = tcp_fk_jacobian(q)
        err = jnp.concatenate([pos - p, rot_error(r, rot)])
        jjt = small_matmul(j, j.T) + damping * jnp.eye(6)
        # dq = J^+ err + 0.05 (I - J^+ J)(q0 - q) with J^+ = J^T (J J^T)^-1, applied to vectors: one solve.
        pull = 0.05 * (q0 - q)
        dq = small_matmul(j.T, spd_solve(jjt, err - small_matmul(j, pull))) + pull
        return jnp.clip(q + jnp.clip(dq, -0.5, 0.5), lo, hi), None

    q, _ = jax.lax.scan(body, q0, None, length=iters)
    return q


_ik_jit = jax.jit(ik, static_argnames=("iters",))


@functools.lru_cache(maxsize=64)
def _ik_cached(pose7: tuple[float, ...], iters: int) -> np.ndarray:
    pose7_j = jnp.asarray(pose7, jnp.float32)
    rot = serl.quat_xyzw_to_mat(pose7_j[3:])
    q = np.asarray(_ik_jit(pose7_j[:3], rot, iters=iters), np.float32)
    q.setflags(write=False)
    return q


def ik_pose7(pose7: np.ndarray, iters: int = 300) -> np.ndarray:
    """Host-side IK of a TCP pose (x, y, z, qx, qy, qz, qw) from `Q_HOME`: jitted once, and memoized per
    pose, since every env and fake robot of a task solves the same nominal reset pose (read-only result)."""
    return _ik_cached(tuple(float(v) for v in np.asarray(pose7, np.float64).reshape(7)), int(iters))
