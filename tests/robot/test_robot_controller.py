"""The impedance controller on CPU MuJoCo: it settles a 1 cm step, and its clip bounds the force."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from symmgrid_mjx.envs import assets
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl


@pytest.fixture(scope="module")
def arm():
    m = assets.compile_scene("peg_insert", "peg_insert_tool")
    m.opt.timestep = 0.005
    pose7 = serl.pose6_to_pose7(jnp.asarray(serl.PEG_INSERT.reset_pose, jnp.float32))
    q0 = np.asarray(fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), iters=200))
    return m, q0, np.asarray(pose7)


def _run(m, q0, target7, params, seconds):
    d = mujoco.MjData(m)
    d.qpos[:7] = q0
    d.qpos[7:9] = 0.01
    mujoco.mj_forward(m, d)
    p0, r0 = fr3.tcp_fk(jnp.asarray(q0, jnp.float32))
    cs = ctl.init_state(p0, serl.mat_to_quat_xyzw(r0))
    step = jax.jit(lambda cs, q, dq, b: ctl.control(params, cs, jnp.asarray(target7[:3]), jnp.asarray(target7[3:]),
                                                    q, dq, b, m.opt.timestep, jnp.asarray(q0)))
    traj, speeds = [], []
    for _ in range(int(seconds / m.opt.timestep)):
        tau, cs = step(cs, jnp.asarray(d.qpos[:7], jnp.float32), jnp.asarray(d.qvel[:7], jnp.float32),
                       jnp.asarray(d.qfrc_bias[:7], jnp.float32))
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
    cs = ctl.init_state(jnp.zeros(3), jnp.array([0.0, 0.0, 0.0, 1.0]))
    q = jnp.asarray(fr3.Q_HOME, jnp.float32)
    tau, cs2 = ctl.control(p, cs, jnp.array([0.3, 0.0, 0.3]), jnp.array([1.0, 0, 0, 0]), q, jnp.zeros(7),
                           jnp.zeros(7), 0.005)
    assert float(jnp.abs(cs2.tau).max()) <= 5.0 + 1e-5  # 1 Nm per ms over a 5 ms substep
    assert ctl.PRECISION.translational_stiffness == 3000 and ctl.PRECISION.rotational_stiffness == 300
    assert ctl.COMPLIANCE.translational_clip == (0.003, 0.003, 0.01)
    with pytest.raises(ValueError, match="translational_stiffness=-1"):
        ctl.ImpedanceParams(translational_stiffness=-1)
