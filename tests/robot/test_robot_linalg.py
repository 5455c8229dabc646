"""The controller's fused linear algebra (`fr3.small_matmul`, `fr3.spd_solve`) against NumPy, and the
controller's torques against the earlier LAPACK formulation and a float64 NumPy reference."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl

EPS32 = float(np.finfo(np.float32).eps)
LO, HI = np.array(fr3.Q_LOW), np.array(fr3.Q_HIGH)


def test_small_matmul_is_matmul():
    rng = np.random.default_rng(0)
    for sa, sb in [((6, 7), (7,)), ((7, 6), (6, 7)), ((4, 4), (4, 4)), ((4,), (4,)), ((3,), (3, 5))]:
        a, b = rng.normal(size=sa).astype(np.float32), rng.normal(size=sb).astype(np.float32)
        np.testing.assert_allclose(np.asarray(fr3.small_matmul(jnp.asarray(a), jnp.asarray(b))), a @ b,
                                   rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="allowed: 1 or 2"):
        fr3.small_matmul(jnp.zeros((2, 3, 3)), jnp.zeros(3))


def _spd_cases(rng, n_each=50):
    """Random SPD 6x6: well conditioned, FR3 J J^T + 1e-6 I at random and near-singular q, and
    J J^T + 1e-6 I of rank-deficient J (singular but for the damping)."""
    jac = jax.jit(fr3.tcp_jacobian)
    cases = []
    for _ in range(n_each):
        m = rng.normal(size=(6, 6))
        cases.append(m @ m.T + 0.5 * np.eye(6))
        q = rng.uniform(LO, HI)
        cases.append(np.asarray(jac(jnp.asarray(q, jnp.float32)), np.float64))
        q[3], q[4] = HI[3], 1e-3 * rng.normal()  # elbow stretched out, wrist axes 4 and 6 aligned
        cases.append(np.asarray(jac(jnp.asarray(q, jnp.float32)), np.float64))
        r = int(rng.integers(3, 6))
        cases.append(rng.normal(size=(6, r)) @ rng.normal(size=(r, 7)) / np.sqrt(r) * 0.5)
    out = []
    for c in cases:
        a = c if c.shape == (6, 6) else c @ c.T + 1e-6 * np.eye(6)
        out.append(a.astype(np.float32))
    return out


def test_spd_solve_matches_numpy_incl_near_singular():
    rng = np.random.default_rng(1)
    solve = jax.jit(fr3.spd_solve)
    worst_cond = 0.0
    for a in _spd_cases(rng):
        a64 = a.astype(np.float64)
        cond = np.linalg.cond(a64)
        worst_cond = max(worst_cond, cond)
        for b in (rng.normal(size=6), rng.normal(size=(6, 7))):
            b = b.astype(np.float32)
            x = np.asarray(solve(jnp.asarray(a), jnp.asarray(b)), np.float64)
            ref = np.linalg.solve(a64, b.astype(np.float64))
            assert x.shape == ref.shape and np.isfinite(x).all()
            # forward error within float32's cond * eps, as np.linalg.solve in float32 ...
            assert np.abs(x - ref).max() <= 2 * cond * EPS32 * np.abs(ref).max()
            # ... and a small backward error: the exact solution of a nearby system
            resid = np.abs(a64 @ x - b).max()
            assert resid <= 20 * EPS32 * np.abs(a64).max() * np.abs(x).max() + 1e-6 * np.abs(b).max()
    assert worst_cond > 1e5  # the near-singular cases are in there


def test_spd_solve_singular_to_float32_stays_finite():
    j = np.zeros((6, 7), np.float32)
    j[:3, :3] = np.eye(3)  # rank 3: the other pivots are exactly the damping, or 0 without it
    for damping in (1e-6, 0.0):
        x = np.asarray(fr3.spd_solve(jnp.asarray(j @ j.T + damping * np.eye(6, dtype=np.float32)), jnp.ones(6)))
        assert np.isfinite(x).all()
    np.testing.assert_allclose(x[:3], 1.0)
    with pytest.raises(ValueError, match=r"allowed: a \(n, n\), b \(n,\) or \(n, m\)"):
        fr3.spd_solve(jnp.eye(6), jnp.ones(5))


def _reference_torque(p, cs, target_pos, target_quat, q, dq, bias, dt, q_ns):
    """The controller's formula in float64 NumPy (FK and Jacobian from fr3, the rest re-derived)."""
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    pos, rot = map(f64, fr3.tcp_fk(jnp.asarray(q)))
    jac = f64(fr3.tcp_jacobian(jnp.asarray(q)))
    ms = dt * 1000.0
    alpha = 1.0 - (1.0 - p.filter_per_ms) ** ms
    eq_pos = (1 - alpha) * f64(cs.eq_pos) + alpha * target_pos
    qt = -target_quat if f64(cs.eq_quat) @ target_quat < 0 else target_quat
    eq_quat = (1 - alpha) * f64(cs.eq_quat) + alpha * qt
    eq_quat /= np.linalg.norm(eq_quat)
    quat = f64(serl.mat_to_quat_xyzw(jnp.asarray(rot, jnp.float32)))
    eq_q = -eq_quat if quat @ eq_quat < 0 else eq_quat
    qi = quat * [-1, -1, -1, 1]
    (ax, ay, az, aw), (bx, by, bz, bw) = qi, eq_q
    vec = np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                    aw * bz + ax * by - ay * bx + az * bw])
    e_pos = np.clip(pos - eq_pos, -np.array(p.translational_clip_neg), p.translational_clip)
    e_rot = np.clip(-rot @ vec, -np.array(p.rotational_clip_neg), p.rotational_clip)
    err = np.concatenate([e_pos, e_rot])
    stiff = np.array([p.translational_stiffness] * 3 + [p.rotational_stiffness] * 3)
    damp = np.array([p.translational_damping] * 3 + [p.rotational_damping] * 3)
    ki = np.array([p.translational_ki] * 3 + [p.rotational_ki] * 3)
    err_int = 0.999 * f64(cs.err_int) + err * dt
    tau_task = jac.T @ (-stiff * err - damp * (jac @ dq) - ki * err_int)
    proj = np.eye(7) - jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), jac)
    k = p.nullspace_stiffness
    tau_ns = proj @ (k * (q_ns - q) - 2 * np.sqrt(k) * dq)
    k1 = p.joint1_nullspace_stiffness
    tau_ns[0] += k1 * (q_ns[0] - q[0]) - 2 * np.sqrt(k1) * dq[0]
    tau = f64(cs.tau) + np.clip(tau_task + tau_ns - f64(cs.tau), -p.torque_rate_per_ms * ms, p.torque_rate_per_ms * ms)
    return np.clip(tau, -np.array(fr3.TORQUE_LIMIT), fr3.TORQUE_LIMIT) + bias


@pytest.mark.parametrize("params", [ctl.COMPLIANCE, ctl.PRECISION])
def test_controller_torque_matches_numpy(params):
    # An unbounded torque rate, so the rate limit does not hide the task and nullspace torques.
    params = dataclasses.replace(params, torque_rate_per_ms=1e6)
    rng = np.random.default_rng(2)
    dt = 0.005
    run = jax.jit(lambda cs, tp, tq, q, dq, b, q_ns: ctl.control(params, cs, tp, tq, q, dq, b, dt, q_ns))
    n_checked = 0
    for i in range(40):
        q = rng.uniform(LO, HI).astype(np.float32)
        if i % 4 == 3:  # near a singularity: stretched elbow, aligned wrist
            q[3], q[4] = HI[3], np.float32(1e-3 * rng.normal())
        dq = rng.normal(size=7).astype(np.float32) * 0.5
        bias = rng.normal(size=7).astype(np.float32)
        pos, rot = fr3.tcp_fk(jnp.asarray(q))
        quat = serl.mat_to_quat_xyzw(rot)
        cs = ctl.ControllerState(eq_pos=pos + 0.01 * rng.normal(size=3).astype(np.float32), eq_quat=quat,
                                 tau=jnp.asarray(rng.normal(size=7), jnp.float32),
                                 err_int=jnp.asarray(1e-3 * rng.normal(size=6), jnp.float32))
        tpos = np.asarray(pos) + 0.005 * rng.normal(size=3)
        tquat = np.asarray(quat) + 0.02 * rng.normal(size=4)
        tquat = (tquat / np.linalg.norm(tquat)).astype(np.float32)
        q_ns = (q + 0.3 * rng.normal(size=7)).astype(np.float32)
        args = (cs, jnp.asarray(tpos, jnp.float32), jnp.asarray(tquat), jnp.asarray(q), jnp.asarray(dq),
                jnp.asarray(bias), jnp.asarray(q_ns))
        tau_new, cs_new = run(*args)
        ref = _reference_torque(params, cs, tpos, tquat.astype(np.float64), q.astype(np.float64),
                                dq.astype(np.float64), bias, dt, q_ns.astype(np.float64))
        scale = 1e-4 * max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(np.asarray(tau_new), ref, rtol=0, atol=scale)
        # cs.tau is the commanded torque before the bias (gravity + Coriolis) is added
        np.testing.assert_allclose(np.asarray(cs_new.tau), ref - bias, rtol=0, atol=scale)
        n_checked += 1
    assert n_checked == 40


def test_ik_reaches_the_reset_pose():
    pose7 = serl.pose6_to_pose7(jnp.asarray(serl.PEG_INSERT.reset_pose, jnp.float32))
    q = fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), iters=200)
    pos, rot = fr3.tcp_fk(q)
    assert np.linalg.norm(np.asarray(pos) - np.asarray(pose7[:3])) < 1e-4
    np.testing.assert_allclose(np.asarray(rot), np.asarray(serl.quat_xyzw_to_mat(pose7[3:])), atol=1e-4)
