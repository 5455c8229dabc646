"""The impedance controller: one cycle against an independent NumPy transcription of SERL's C++ law at
1 kHz, the per-substep scaling for any dt, and on CPU MuJoCo: it settles a 1 cm step and its clip bounds
the force.

The transcription follows serl_franka_controllers' src/cartesian_impedance_controller.cpp `update()`
(lines 134-221, `saturateTorqueRate` 233-243) and include/serl_franka_controllers/pseudo_inversion.h line
by line, in float64 NumPy (the pseudo-inverse by np.linalg.svd, the slerp as Eigen's). The robot's
inputs to it (O_T_EE, the zero Jacobian) come from the FR3 model, `fr3.tcp_fk_jacobian`.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from symmgrid_mjx.envs import assets
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl

LO, HI = np.array(fr3.Q_LOW), np.array(fr3.Q_HIGH)


# ---------------------------------------------------------------- the C++ law, in NumPy
def _eigen_quat_from_matrix(m):
    """Eigen::Quaterniond(const Matrix3d&) (Shepperd's method, Eigen's branch order); xyzw."""
    t = np.trace(m)
    q = np.zeros(4)
    if t > 0:
        t = np.sqrt(t + 1.0)
        q[3] = 0.5 * t
        t = 0.5 / t
        q[:3] = [(m[2, 1] - m[1, 2]) * t, (m[0, 2] - m[2, 0]) * t, (m[1, 0] - m[0, 1]) * t]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        t = np.sqrt(m[i, i] - m[j, j] - m[k, k] + 1.0)
        q[i] = 0.5 * t
        t = 0.5 / t
        q[3] = (m[k, j] - m[j, k]) * t
        q[j] = (m[j, i] + m[i, j]) * t
        q[k] = (m[k, i] + m[i, k]) * t
    return q


def _eigen_quat_mul(a, b):
    """Eigen's a * b, xyzw: w = aw bw - av.bv, v = aw bv + bw av + av x bv."""
    av, aw, bv, bw = a[:3], a[3], b[:3], b[3]
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv), [aw * bw - av @ bv]])


def _eigen_quat_inverse(a):
    return np.concatenate([-a[:3], a[3:]]) / (a @ a)


def _eigen_slerp(a, t, b):
    """Eigen's `a.slerp(t, b)` (Quaternion.h)."""
    d = a @ b
    abs_d = abs(d)
    if abs_d >= 1.0 - np.finfo(np.float64).eps:
        s0, s1 = 1.0 - t, t
    else:
        theta = np.arccos(abs_d)
        s0, s1 = np.sin((1.0 - t) * theta) / np.sin(theta), np.sin(t * theta) / np.sin(theta)
    if d < 0:
        s1 = -s1
    return s0 * a + s1 * b


def _pseudo_inverse(m, damped=True):
    """pseudo_inversion.h:16-28, with NumPy's SVD in place of Eigen's JacobiSVD."""
    lam = 0.2 if damped else 0.0
    u, s, vt = np.linalg.svd(m, full_matrices=True)
    s_ = np.zeros_like(m)
    for i in range(len(s)):
        s_[i, i] = s[i] / (s[i] * s[i] + lam * lam)
    return vt.T @ s_.T @ u.T


def serl_update(c, target, q, dq, coriolis, tau_j_d):
    """One `update()` (cpp:134-221) at 1 kHz. `c`: the controller object's members (dict of float64
    arrays; the 6x6 matrices full), `target`: its dynamic_reconfigure / equilibrium-pose targets.
    Returns (tau_d as commanded, the members after the cycle)."""
    c = {k: np.array(v, np.float64) for k, v in c.items()}
    pos_j, rot_j, jac_j = fr3.tcp_fk_jacobian(jnp.asarray(q, jnp.float32))
    position, rot, jacobian = (np.asarray(x, np.float64) for x in (pos_j, rot_j, jac_j))
    orientation = _eigen_quat_from_matrix(rot)
    error = np.zeros(6)
    error[:3] = position - c["position_d"]
    for i in range(3):
        error[i] = min(max(error[i], target["translational_clip_min"][i]), target["translational_clip_max"][i])
    if c["orientation_d"] @ orientation < 0.0:
        orientation = -orientation
    error_quaternion = _eigen_quat_mul(_eigen_quat_inverse(orientation), c["orientation_d"])
    error[3:] = error_quaternion[:3]
    error[3:] = -rot @ error[3:]
    for i in range(3):
        error[i + 3] = min(max(error[i + 3], target["rotational_clip_min"][i]), target["rotational_clip_max"][i])
    c["error_i"][:3] = np.minimum(np.maximum(c["error_i"][:3] + error[:3], -0.1), 0.1)
    c["error_i"][3:] = np.minimum(np.maximum(c["error_i"][3:] + error[3:], -0.3), 0.3)

    jacobian_transpose_pinv = _pseudo_inverse(jacobian.T)
    tau_task = jacobian.T @ (-c["cartesian_stiffness"] @ error - c["cartesian_damping"] @ (jacobian @ dq)
                             - c["Ki"] @ c["error_i"])
    qe = c["q_d_nullspace"] - q
    qe[0] = qe[0] * c["joint1_nullspace_stiffness"]
    dqe = np.array(dq, np.float64)
    dqe[0] = dqe[0] * 2.0 * np.sqrt(c["joint1_nullspace_stiffness"])
    tau_nullspace = (np.eye(7) - jacobian.T @ jacobian_transpose_pinv) @ (
        c["nullspace_stiffness"] * qe - (2.0 * np.sqrt(c["nullspace_stiffness"])) * dqe)
    tau_d = tau_task + tau_nullspace + coriolis
    delta_tau_max = 1.0
    tau_d = np.array([tau_j_d[i] + max(min(tau_d[i] - tau_j_d[i], delta_tau_max), -delta_tau_max)
                      for i in range(7)])

    f = 0.005  # filter_params_
    for k in ("cartesian_stiffness", "cartesian_damping", "nullspace_stiffness", "joint1_nullspace_stiffness", "Ki"):
        c[k] = f * target[k] + (1.0 - f) * c[k]
    c["position_d"] = f * target["position_d"] + (1.0 - f) * c["position_d"]
    c["orientation_d"] = _eigen_slerp(c["orientation_d"], f, target["orientation_d"])
    return tau_d, c


def _targets(p: ctl.ImpedanceParams, pos, quat):
    """complianceParamCallback (cpp:245-273) and equilibriumPoseCallback (cpp:275-285) for `p`."""
    diag = lambda t, r: np.diag([t] * 3 + [r] * 3)  # noqa: E731
    return {
        "cartesian_stiffness": diag(p.translational_stiffness, p.rotational_stiffness),
        "cartesian_damping": diag(p.translational_damping, p.rotational_damping),
        "Ki": diag(p.translational_ki, p.rotational_ki),
        "nullspace_stiffness": p.nullspace_stiffness,
        "joint1_nullspace_stiffness": p.joint1_nullspace_stiffness,
        "translational_clip_min": -np.array(p.translational_clip_neg),
        "translational_clip_max": np.array(p.translational_clip),
        "rotational_clip_min": -np.array(p.rotational_clip_neg),
        "rotational_clip_max": np.array(p.rotational_clip),
        "position_d": np.asarray(pos, np.float64),
        "orientation_d": np.asarray(quat, np.float64),
    }


def _members(cs: ctl.ControllerState):
    g = lambda x: np.asarray(x, np.float64)  # noqa: E731
    return {
        "position_d": g(cs.eq_pos), "orientation_d": g(cs.eq_quat), "error_i": g(cs.err_int),
        "cartesian_stiffness": np.diag(g(cs.stiffness)), "cartesian_damping": np.diag(g(cs.damping)),
        "Ki": np.diag(g(cs.ki)), "nullspace_stiffness": g(cs.nullspace_stiffness),
        "joint1_nullspace_stiffness": g(cs.joint1_nullspace_stiffness), "q_d_nullspace": g(cs.q_nullspace),
    }


def _random_params(rng):
    """Uniform in the dynamic_reconfigure ranges (cfg/compliance_param.cfg:8-27)."""
    u = lambda hi, lo=0.0: float(rng.uniform(lo, hi))  # noqa: E731
    return ctl.ImpedanceParams(
        translational_stiffness=u(6000), translational_damping=u(400), rotational_stiffness=u(300),
        rotational_damping=u(30), nullspace_stiffness=u(100), joint1_nullspace_stiffness=u(100),
        translational_clip=tuple(u(0.1, 0.001) for _ in range(3)),
        translational_clip_neg=tuple(u(0.1, 0.001) for _ in range(3)),
        rotational_clip=tuple(u(0.1, 0.001) for _ in range(3)),
        rotational_clip_neg=tuple(u(0.1, 0.001) for _ in range(3)),
        translational_ki=u(100), rotational_ki=u(100),
    )


def _unit(v):
    return (v / np.linalg.norm(v)).astype(np.float32)


def _random_case(rng, p: ctl.ImpedanceParams):
    """A random robot state, equilibrium target and (filtered) controller memory around it."""
    q = rng.uniform(LO, HI).astype(np.float32)
    if rng.uniform() < 0.25:  # near a singularity: stretched elbow, aligned wrist
        q[3], q[4] = HI[3], np.float32(1e-3 * rng.normal())
    dq = (0.5 * rng.normal(size=7)).astype(np.float32)
    pos, rot = (np.asarray(x) for x in fr3.tcp_fk(jnp.asarray(q)))
    quat = np.asarray(serl.mat_to_quat_xyzw(jnp.asarray(rot)))
    far = rng.uniform() < 0.3  # some errors far beyond the clips, some within
    cs = ctl.ControllerState(
        eq_pos=(pos + (0.1 if far else 0.005) * rng.normal(size=3)).astype(np.float32),
        eq_quat=_unit(quat * rng.choice([-1, 1]) + (0.3 if far else 0.02) * rng.normal(size=4)),
        tau=np.zeros(7, np.float32),  # set from the unsaturated torque below
        err_int=rng.uniform(-1, 1, 6).astype(np.float32) * np.array([0.1] * 3 + [0.3] * 3, np.float32),
        stiffness=rng.uniform(0, 1, 6).astype(np.float32) * np.array([6000] * 3 + [300] * 3, np.float32),
        damping=rng.uniform(0, 1, 6).astype(np.float32) * np.array([400] * 3 + [30] * 3, np.float32),
        ki=rng.uniform(0, 100, 6).astype(np.float32),
        nullspace_stiffness=np.float32(rng.uniform(0, 100)),
        joint1_nullspace_stiffness=np.float32(rng.uniform(0, 100)),
        q_nullspace=(q + 0.3 * rng.normal(size=7)).astype(np.float32),
    )
    tpos = (np.asarray(cs.eq_pos) + 0.02 * rng.normal(size=3)).astype(np.float32)
    tquat = _unit(np.asarray(cs.eq_quat) + (0.5 if far else 0.05) * rng.normal(size=4))
    gravity = (10 * rng.normal(size=7)).astype(np.float32)
    bias = (gravity + rng.normal(size=7)).astype(np.float32)  # Coriolis ~1 Nm
    # tau_J_d within +-2 Nm of the unsaturated command: the 1 Nm rate limit binds on some joints only.
    free, _ = serl_update(_members(cs), _targets(p, tpos, tquat), q.astype(np.float64), dq.astype(np.float64),
                          (bias - gravity).astype(np.float64), np.full(7, 0.0) + 1e9)
    cs = cs.replace(tau=(free - 1e9 + rng.uniform(-2, 2, 7)).astype(np.float32))
    return cs, tpos, tquat, q, dq, bias, gravity


def _stack(items):
    return jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *items)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_1khz_cycle_matches_the_cpp_transcription(seed):
    rng = np.random.default_rng(seed)
    p = {0: ctl.COMPLIANCE, 1: ctl.PRECISION}.get(seed) or _random_params(rng)
    cases = [_random_case(rng, p) for _ in range(48)]
    run = jax.jit(jax.vmap(lambda cs, tp, tq, q, dq, b, g: ctl.control(p, cs, tp, tq, q, dq, b, 0.001, g)))
    tau, cs_new = run(*_stack(cases))
    bound = 0
    for i, (cs, tpos, tquat, q, dq, bias, gravity) in enumerate(cases):
        tau_d, c = serl_update(_members(cs), _targets(p, tpos, tquat), q.astype(np.float64), dq.astype(np.float64),
                               (bias - gravity).astype(np.float64), np.asarray(cs.tau, np.float64))
        bound += int(np.sum(np.abs(tau_d - np.asarray(cs.tau)) > 1.0 - 1e-9))

        def close(got, want, what, i=i):
            want = np.asarray(want, np.float64)
            np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-4 * max(1.0, np.abs(want).max()),
                                       err_msg=f"case {i}: {what}")

        close(cs_new.tau[i], tau_d, "tau_d (tau_J_d of the next cycle)")
        limit = np.array(fr3.TORQUE_LIMIT)  # the sim's actuator range, on top of the robot's gravity
        close(tau[i], np.clip(tau_d + gravity, -limit, limit), "applied torque")
        got = jax.tree.map(lambda x, i=i: x[i], cs_new)
        m = _members(got)
        for k in ("position_d", "orientation_d", "error_i", "nullspace_stiffness", "joint1_nullspace_stiffness",
                  "q_d_nullspace"):
            close(m[k], c[k], k)
        for k in ("cartesian_stiffness", "cartesian_damping", "Ki"):
            close(np.diag(m[k]), np.diag(c[k]), k)
    assert bound > 20  # the rate limit bound on many joints (and not on others: tau_d is checked)


def test_a_substep_of_n_ms_is_n_1khz_cycles_with_its_inputs_held():
    """Filter, error sum and rate limit scale with dt: one 4 ms cycle = four 1 ms cycles of the same robot
    state, for the filtered targets exactly, for the error sum where the error is held (the equilibrium at
    its target), and for the rate limit where it binds throughout (the torque itself follows the filtered
    gains, which move between the four cycles)."""
    rng = np.random.default_rng(5)
    p = ctl.PRECISION
    cs, tpos, tquat, q, dq, bias, gravity = _random_case(rng, p)
    cs = cs.replace(err_int=jnp.zeros(6), tau=jnp.zeros(7), eq_pos=jnp.asarray(tpos), eq_quat=jnp.asarray(tquat))
    step = jax.jit(ctl.control, static_argnums=(0, 7))
    _, once = step(p, cs, tpos, tquat, q, dq, bias, 0.004, gravity)
    many = cs
    for _ in range(4):
        _, many = step(p, many, tpos, tquat, q, dq, bias, 0.001, gravity)
    for k in ("eq_pos", "eq_quat", "err_int", "stiffness", "damping", "ki", "nullspace_stiffness",
              "joint1_nullspace_stiffness", "q_nullspace"):
        np.testing.assert_allclose(np.asarray(getattr(once, k)), np.asarray(getattr(many, k)), rtol=2e-6, atol=1e-6,
                                   err_msg=k)
    # SERL's 1 Nm per 1 kHz cycle: 4 Nm over a 4 ms substep, as four cycles where it binds in each.
    assert float(jnp.abs(once.tau).max()) <= 4.0 + 1e-5
    sat = np.abs(np.asarray(once.tau)) > 4.0 - 1e-5
    assert sat.sum() >= 4
    np.testing.assert_allclose(np.asarray(many.tau)[sat], np.asarray(once.tau)[sat], atol=1e-5)
    tau, _ = step(p, cs, tpos, tquat, q, dq, bias, 0.004, gravity)
    np.testing.assert_allclose(np.asarray(tau), np.clip(np.asarray(once.tau) + gravity, -87, 87), rtol=1e-6)


def test_state_starts_at_the_pose_and_joints_and_new_pose_zeroes_the_sum():
    q = np.asarray(fr3.Q_HOME, np.float32) + 0.1
    pos, rot = fr3.tcp_fk(jnp.asarray(q))
    cs = ctl.init_state(pos, serl.mat_to_quat_xyzw(rot), q, ctl.PRECISION)
    np.testing.assert_array_equal(np.asarray(cs.q_nullspace), q)
    np.testing.assert_allclose(np.asarray(cs.stiffness), [3000] * 3 + [300] * 3)
    np.testing.assert_allclose(np.asarray(cs.ki), [0.1] * 6)
    assert float(cs.joint1_nullspace_stiffness) == 100.0 and float(cs.nullspace_stiffness) == pytest.approx(0.2)
    cs = cs.replace(err_int=jnp.ones(6))
    np.testing.assert_array_equal(np.asarray(ctl.new_pose(cs).err_int), np.zeros(6))
    # At rest on its own equilibrium and nullspace target, the cycle commands gravity only.
    cs = ctl.new_pose(cs)
    g = np.arange(7, dtype=np.float32)
    tau, _ = ctl.control(ctl.PRECISION, cs, pos, serl.mat_to_quat_xyzw(rot), jnp.asarray(q), jnp.zeros(7),
                         jnp.asarray(g), 0.001, jnp.asarray(g))
    np.testing.assert_allclose(np.asarray(tau), g, atol=1e-3)


# ---------------------------------------------------------------- on CPU MuJoCo
@pytest.fixture(scope="module")
def arm():
    m = assets.compile_scene("peg_insert", "peg_insert_tool")
    m.opt.timestep = 0.005
    pose7 = serl.pose6_to_pose7(jnp.asarray(serl.PEG_INSERT.reset_pose, jnp.float32))
    q0 = np.asarray(fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), iters=200))
    return m, q0, np.asarray(pose7)


def _gravity(m, d):
    jnt = m.dof_jntid[:7]
    body = m.jnt_bodyid[jnt]
    return ctl.subtree_gravity(d.xaxis[jnt], d.xanchor[jnt], d.subtree_com[body], m.body_subtreemass[body],
                               m.opt.gravity)


def test_subtree_gravity_is_the_gravity_part_of_qfrc_bias(arm):
    m, q0, _ = arm
    d = mujoco.MjData(m)
    d.qpos[:7] = q0 + 0.3
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(_gravity(m, d), d.qfrc_bias[:7], atol=1e-9)  # at rest: gravity only
    d.qvel[:] = 1.0
    mujoco.mj_forward(m, d)
    assert np.abs(d.qfrc_bias[:7] - _gravity(m, d)).max() > 0.1  # moving: Coriolis on top


def _run(m, q0, target7, params, seconds):
    d = mujoco.MjData(m)
    d.qpos[:7] = q0
    d.qpos[7:9] = 0.01
    mujoco.mj_forward(m, d)
    p0, r0 = fr3.tcp_fk(jnp.asarray(q0, jnp.float32))
    cs = ctl.init_state(p0, serl.mat_to_quat_xyzw(r0), q0, params)
    step = jax.jit(lambda cs, q, dq, b, g: ctl.control(params, cs, jnp.asarray(target7[:3]), jnp.asarray(target7[3:]),
                                                       q, dq, b, m.opt.timestep, g))
    traj, speeds = [], []
    for _ in range(int(seconds / m.opt.timestep)):
        tau, cs = step(cs, jnp.asarray(d.qpos[:7], jnp.float32), jnp.asarray(d.qvel[:7], jnp.float32),
                       jnp.asarray(d.qfrc_bias[:7], jnp.float32), jnp.asarray(_gravity(m, d), jnp.float32))
        d.ctrl[:7] = np.asarray(tau)
        d.ctrl[7] = 0.01
        mujoco.mj_step(m, d)
        traj.append(d.site("tcp").xpos.copy())
        speeds.append(np.linalg.norm(d.site("tcp").xpos - traj[-2]) / m.opt.timestep if len(traj) > 1 else 0.0)
    return np.array(traj), np.array(speeds)


def test_settles_a_1cm_step(arm):
    m, q0, pose7 = arm
    target = pose7.copy()
    target[0] += 0.01
    traj, _ = _run(m, q0, target, ctl.COMPLIANCE, seconds=3.0)
    assert np.linalg.norm(traj[-1] - target[:3]) < 1e-3
    assert np.abs(traj[-40:] - traj[-1]).max() < 2e-4  # settled, not oscillating


def test_error_clip_bounds_speed_and_force(arm):
    m, q0, pose7 = arm
    target = pose7.copy()
    target[0] += 0.05  # 5 cm away, far beyond the 3 mm xy clip
    _, speeds = _run(m, q0, target, ctl.COMPLIANCE, seconds=1.0)
    p = ctl.COMPLIANCE
    f_max = p.translational_stiffness * p.translational_clip[0]  # 6 N
    v_terminal = f_max / p.translational_damping  # ~6.7 cm/s when the clipped spring balances damping
    assert speeds.max() < 1.5 * v_terminal
    with_clip = ctl.ImpedanceParams(translational_clip=(0.05,) * 3, translational_clip_neg=(0.05,) * 3)
    _, fast = _run(m, q0, target, with_clip, seconds=1.0)
    assert fast.max() > 2 * speeds.max()  # the clip is what limits it


def test_torque_rate_limit_and_presets():
    p = ctl.COMPLIANCE
    q = jnp.asarray(fr3.Q_HOME, jnp.float32)
    cs = ctl.init_state(jnp.zeros(3), jnp.array([0.0, 0.0, 0.0, 1.0]), q, p)
    tau, cs2 = ctl.control(p, cs, jnp.array([0.3, 0.0, 0.3]), jnp.array([1.0, 0, 0, 0]), q, jnp.zeros(7),
                           jnp.zeros(7), 0.005, jnp.zeros(7))
    assert float(jnp.abs(cs2.tau).max()) <= 5.0 + 1e-5  # 1 Nm per ms over a 5 ms substep
    assert ctl.PRECISION.translational_stiffness == 3000 and ctl.PRECISION.rotational_stiffness == 300
    assert ctl.COMPLIANCE.translational_clip == (0.003, 0.003, 0.01)
    with pytest.raises(ValueError, match="translational_stiffness=-1"):
        ctl.ImpedanceParams(translational_stiffness=-1)
