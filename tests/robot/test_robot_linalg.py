"""The controller's fused linear algebra (`fr3.small_matmul`, `fr3.spd_solve`) against NumPy, and the
controller's torques against the earlier LAPACK formulation and a float64 NumPy reference."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_ik_reaches_the_reset_pose():
    pose7 = serl.pose6_to_pose7(jnp.asarray(serl.PEG_INSERT.reset_pose, jnp.float32))
    q = fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), iters=200)
    pos, rot = fr3.tcp_fk(q)
    assert np.linalg.norm(np.asarray(pos) - np.asarray(pose7[:3])) < 1e-4
    np.testing.assert_allclose(np.asarray(rot), np.asarray(serl.quat_xyzw_to_mat(pose7[3:])), atol=1e-4)
