"""FR3 kinematics: MJCF and our analytic FK against an independent standard-DH computation."""

import math

import jax.numpy as jnp
import mujoco
import numpy as np

from symmgrid_mjx.envs import assets
from symmgrid_mjx.robot import fr3

Q_HOME = np.array([0, -math.pi / 4, 0, -3 * math.pi / 4, 0, math.pi / 2, math.pi / 4])


def _independent_dh(q):
    """Craig's modified DH written out from Franka's table, flange and hand offsets appended."""
    table = [  # a, d, alpha
        (0, 0.333, 0), (0, 0, -math.pi / 2), (0, 0.316, math.pi / 2), (0.0825, 0, math.pi / 2),
        (-0.0825, 0.384, -math.pi / 2), (0, 0, math.pi / 2), (0.088, 0, math.pi / 2),
    ]
    t = np.eye(4)
    for (a, d, al), th in zip(table, q, strict=True):
        rx = np.array([[1, 0, 0, 0], [0, np.cos(al), -np.sin(al), 0], [0, np.sin(al), np.cos(al), 0], [0, 0, 0, 1]])
        tx = np.eye(4)
        tx[0, 3] = a
        rz = np.array([[np.cos(th), -np.sin(th), 0, 0], [np.sin(th), np.cos(th), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        tz = np.eye(4)
        tz[2, 3] = d
        t = t @ rx @ tx @ rz @ tz
    flange = np.eye(4)
    flange[2, 3] = 0.107
    hand = np.eye(4)
    c, s = np.cos(-math.pi / 4), np.sin(-math.pi / 4)
    hand[:2, :2] = [[c, -s], [s, c]]
    tcp = np.eye(4)
    tcp[2, 3] = 0.1034
    return t @ flange @ hand @ tcp


def _mj_tcp(m, q):
    d = mujoco.MjData(m)
    d.qpos[:7] = q
    mujoco.mj_forward(m, d)
    return d.site("tcp").xpos.copy(), d.site("tcp").xmat.reshape(3, 3).copy()


def test_home_fk_matches_independent_dh_within_1mm():
    m = assets.compile_scene("peg_insert", "peg_insert_tool")
    want = _independent_dh(Q_HOME)
    pos, rot = _mj_tcp(m, Q_HOME)
    assert np.linalg.norm(pos - want[:3, 3]) < 1e-3
    np.testing.assert_allclose(rot, want[:3, :3], atol=1e-4)
    # Franka's documented home TCP: x 0.307 m, z 0.487 m (flange + hand).
    np.testing.assert_allclose(pos, [0.3069, 0.0, 0.4869], atol=1e-3)


def test_analytic_fk_and_jacobian_match_mujoco_at_random_q():
    m = assets.compile_scene("peg_insert", "peg_insert_tool")
    rng = np.random.default_rng(0)
    lo, hi = np.array(fr3.Q_LOW), np.array(fr3.Q_HIGH)
    for _ in range(5):
        q = rng.uniform(lo, hi)
        pos, rot = _mj_tcp(m, q)
        p2, r2 = fr3.tcp_fk(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(p2, pos, atol=1e-5)
        np.testing.assert_allclose(r2, rot, atol=1e-5)
        d = mujoco.MjData(m)
        d.qpos[:7] = q
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, m.site("tcp").id)
        np.testing.assert_allclose(fr3.tcp_jacobian(jnp.asarray(q, jnp.float32)), np.vstack([jp, jr])[:, :7], atol=1e-4)


def test_ik_reaches_the_reset_pose():
    from symmgrid_mjx.robot import serl

    pose7 = serl.pose6_to_pose7(jnp.asarray(serl.PEG_INSERT.reset_pose, jnp.float32))
    rot = serl.quat_xyzw_to_mat(pose7[3:])
    q = fr3.ik(pose7[:3], rot, iters=200)
    p, r = fr3.tcp_fk(q)
    assert float(jnp.linalg.norm(p - pose7[:3])) < 1e-4
    assert float(jnp.abs(r - rot).max()) < 1e-3
    assert np.all(np.asarray(q) >= np.array(fr3.Q_LOW)) and np.all(np.asarray(q) <= np.array(fr3.Q_HIGH))


def test_asset_dir_and_model_facts():
    root = assets.asset_dir()
    assert (root / "fr3.xml").is_file()
    m = assets.compile_scene("peg_insert", "peg_insert_tool")
    np.testing.assert_allclose(m.actuator_ctrlrange[:7, 1], fr3.TORQUE_LIMIT)
    np.testing.assert_allclose(m.jnt_range[:7, 0], fr3.Q_LOW)
    assert {m.camera(i).name for i in range(m.ncam)} == {"wrist_1", "wrist_2", "front"}
