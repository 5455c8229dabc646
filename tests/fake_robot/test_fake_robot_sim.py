"""The fake robot's simulation in process: the shared F/T readout (`envs.wrench`, SERL's K_F_ext_hat_K)
and gripper reading, the same in the MJX env at the same state, SERL's server quaternion convention,
every registered task served from its registry scene (a held tool stops the fingers), and the one-line
refusal of an unknown or unsimulated task."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.transform import Rotation

from symmgrid_mjx.envs import EnvConfig, assets, registry
from symmgrid_mjx.envs.base import Env
from symmgrid_mjx.envs.tasks.peg_insert import PEG_RADIUS
from symmgrid_mjx.envs.wrench import external_wrench
from symmgrid_mjx.fake_robot import FakeRobot, main
from symmgrid_mjx.fake_robot.sim import quat_as_serl_server
from symmgrid_mjx.robot import fr3, serl


def test_quaternion_matches_scipy_from_matrix_as_serl_server_uses_it() -> None:
    """franka_server.py `_set_currpos`: `R.from_matrix(O_T_EE[:3, :3]).as_quat()`, sign included."""
    rots = Rotation.random(500, random_state=0)
    tool_down = Rotation.from_euler("xyz", np.stack([np.full(50, 3.11), np.full(50, 0.0147),
                                                     np.linspace(-0.55, 0.55, 50)], -1))
    for r in (*rots, *tool_down, *Rotation.from_euler("xyz", [[np.pi, 0, 0], [-3.14, 0, 0.1]])):
        m = r.as_matrix()
        np.testing.assert_allclose(quat_as_serl_server(m), Rotation.from_matrix(m).as_quat(), atol=1e-12)
    assert all(quat_as_serl_server(r.as_matrix())[0] > 0.9 for r in tool_down)  # x > 0: no flips near rx = pi


def _base_frame_formula(rot, f_s, t_s, mass, com_local, g):
    """The earlier readout (environment on the hand, base frame, about the flange), the reference."""
    mg = jnp.array([0.0, 0.0, -mass * g])
    com = rot @ jnp.asarray(com_local, jnp.float32)
    return -(rot @ f_s) - mg, -(rot @ t_s) - jnp.cross(com, mg)


def test_external_wrench_is_the_base_frame_wrench_moved_to_the_tcp_frame() -> None:
    """K_F_ext_hat_K = -[R_K^T f; R_K^T (tau_flange + (p_flange - p_tcp) x f)], jitted or not."""
    rng = np.random.default_rng(0)
    mass, gravity = 1.2345678, np.array([0.0, 0.0, -9.81])
    com_local = rng.normal(size=3) * 0.05
    g = float(np.linalg.norm(gravity))
    shared = jax.jit(lambda *a: external_wrench(*a, mass, com_local, gravity))
    for _ in range(20):
        rot, rk = (np.linalg.qr(rng.normal(size=(3, 3)))[0].astype(np.float32) for _ in range(2))
        p_fl, p_k = (rng.normal(size=3).astype(np.float32) * 0.3 for _ in range(2))
        f_s, t_s = (rng.normal(size=3).astype(np.float32) * 20 for _ in range(2))
        fb, tb = (np.asarray(x, np.float64) for x in _base_frame_formula(rot, f_s, t_s, mass, com_local, g))
        want_f = -rk.T @ fb
        want_t = -rk.T @ (tb + np.cross(p_fl - p_k, fb))
        for got in (shared(f_s, t_s, rot, p_fl, rk, p_k),
                    external_wrench(f_s, t_s, rot, p_fl, rk, p_k, mass, com_local, gravity)):
            assert got[0].dtype == jnp.float32 and got[0].shape == (3,) == got[1].shape
            np.testing.assert_allclose(np.asarray(got[0]), want_f, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(np.asarray(got[1]), want_t, rtol=1e-5, atol=1e-4)


def _static_push(push: np.ndarray, point_below_tcp: np.ndarray):
    """The peg scene at the reset joints (tool pointing down), held still against gravity and against
    `push` (N, base frame) applied to the hand at `point_below_tcp` (m, base offset from the TCP)."""
    rec = registry.get_task("peg_insert")
    m = assets.compile_scene(rec.task_cls.scene, rec.task_cls.tool)
    ids = assets.ModelIds.from_model(m)
    d = mujoco.MjData(m)
    d.qpos[ids.arm_qpos] = fr3.ik_pose7(np.asarray(serl.pose6_to_pose7(jnp.asarray(rec.params.reset_pose))))
    d.qpos[ids.finger_qpos] = d.ctrl[ids.gripper_actuator] = rec.task_cls(m, rec.params).finger_opening()
    mujoco.mj_forward(m, d)
    point = d.site_xpos[ids.tcp_site] + point_below_tcp
    qfrc_push = np.zeros(m.nv)
    mujoco.mj_applyFT(m, d, push, np.zeros(3), point, ids.hand_body, qfrc_push)
    d.xfrc_applied[ids.hand_body, :3] = push  # at the hand's COM, plus the moment that moves it to `point`
    d.xfrc_applied[ids.hand_body, 3:] = np.cross(point - d.xipos[ids.hand_body], push)
    d.qfrc_applied[:] = d.qfrc_bias - qfrc_push  # no acceleration: a static load on the sensor
    mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-6
    return m, d, ids


def _readout(m, d, ids):
    return external_wrench(d.sensordata[ids.force_adr : ids.force_adr + 3],
                           d.sensordata[ids.torque_adr : ids.torque_adr + 3],
                           d.site_xmat[ids.flange_site].reshape(3, 3), d.site_xpos[ids.flange_site],
                           d.site_xmat[ids.tcp_site].reshape(3, 3), d.site_xpos[ids.tcp_site],
                           ids.hand_subtree_mass, ids.hand_subtree_com_local, m.opt.gravity)


def test_external_wrench_removes_the_hand_weight_at_rest() -> None:
    """A still arm in free space: the flange sensor reads only the hand's weight, the readout ~0."""
    m, d, ids = _static_push(np.zeros(3), np.zeros(3))
    assert np.linalg.norm(d.sensordata[ids.force_adr : ids.force_adr + 3]) > 5.0  # it carries the weight
    force, torque = _readout(m, d, ids)
    assert np.abs(np.asarray(force)).max() < 1e-3 and np.abs(np.asarray(torque)).max() < 1e-3


def test_push_along_base_z_reads_in_the_tcp_frame_with_libfranka_sign() -> None:
    """Tool pointing down (TCP z = -base z, y = -base y): a 10 N push up on the hand through the TCP.

    In the base frame (environment on the hand) that was +10 N along z. SERL sends K_F_ext_hat_K: in the
    TCP frame the push is -10 N along z_K, and libfranka counts the robot's reaction (robot on the
    environment) positive, so z reads +10. A push along base +x reads -10 along x_K (the frame keeps x,
    the sign flips); one 5 cm off the TCP along base x adds the moment about the TCP, not the flange."""
    f = 10.0
    m, d, ids = _static_push(np.array([0.0, 0.0, f]), np.zeros(3))
    rk = d.site_xmat[ids.tcp_site].reshape(3, 3)
    assert rk[2, 2] < -0.99 and rk[1, 1] < -0.99  # tool down
    force, torque = (np.asarray(x) for x in _readout(m, d, ids))
    np.testing.assert_allclose(force, -rk.T @ [0.0, 0.0, f], atol=2e-3)
    assert force[2] == pytest.approx(f, abs=0.05) and abs(force[0]) < 0.3
    np.testing.assert_allclose(torque, 0.0, atol=2e-3)  # through the TCP: no moment about it

    m, d, ids = _static_push(np.array([f, 0.0, 0.0]), np.zeros(3))
    force, torque = (np.asarray(x) for x in _readout(m, d, ids))
    assert force[0] == pytest.approx(-f, abs=0.05)
    np.testing.assert_allclose(torque, 0.0, atol=2e-3)

    r = np.array([0.05, 0.0, 0.0])
    m, d, ids = _static_push(np.array([0.0, 0.0, f]), r)
    rk = d.site_xmat[ids.tcp_site].reshape(3, 3)
    force, torque = (np.asarray(x) for x in _readout(m, d, ids))
    # About the TCP, base frame: r x F = (0, -0.5, 0) N m; negated and rotated: -0.5 along y_K.
    np.testing.assert_allclose(torque, -rk.T @ np.cross(r, [0.0, 0.0, f]), atol=2e-3)
    assert torque[1] == pytest.approx(-0.5, abs=0.01)


@pytest.mark.parametrize("gripper", ["franka", "robotiq"])
def test_sim_and_fake_server_read_the_same_state_alike(gripper: str) -> None:
    """The MJX env's observation and the fake server's /getstate (through SERL's wrappers) at one physics
    state with a load on the hand and a moving arm: gripper reading, wrench and the rest of `state`."""
    params = dataclasses.replace(serl.PEG_INSERT, gripper=gripper)
    env = Env(EnvConfig(task="peg_insert", impl="jax", cameras=()), registry.get_task("peg_insert").task_cls,
              params=params)
    robot = FakeRobot("peg_insert", image_size=32, params=params)
    try:
        m, d = robot.m, robot.d
        rng = np.random.default_rng(1)
        d.qvel[robot.ids.arm_dof] = rng.normal(size=7) * 0.05
        d.xfrc_applied[robot.ids.hand_body] = [3.0, -4.0, 12.0, 0.2, -0.1, 0.3]
        mujoco.mj_forward(m, d)
        s = robot.state()
        reset7 = np.asarray(s["pose"], np.float32) + np.array([0.01, -0.02, 0.03, 0, 0, 0, 0], np.float32)
        fake = np.asarray(serl.flat_state(*(np.asarray(s[k], np.float32) for k in ("pose", "vel", "force",
                                                                                  "torque", "gripper_pos")),
                                          reset7))
        dx = mjx.put_data(m, d, impl="jax")
        info = {"reset_pose": jnp.asarray(reset7), "reset_step": jnp.zeros(()), "step_count": jnp.ones((), jnp.int32)}
        sim = np.asarray(env._observe(dx, info)[1]["state"])
        assert np.linalg.norm(fake[serl.STATE_SLICES["tcp_force"]]) > 5.0  # the load is read
        np.testing.assert_allclose(sim, fake, rtol=1e-5, atol=1e-4)
        want = 2 * PEG_RADIUS if gripper == "franka" else 191  # 255 * (1 - 0.02 / 0.08)
        assert sim[0] == pytest.approx(want, abs=1e-5) and s["gripper_pos"] == pytest.approx(want, abs=1e-5)
        assert isinstance(s["gripper_pos"], int if gripper == "robotiq" else float)
    finally:
        robot.stop()


def test_every_registered_task_is_served() -> None:
    """The scene, tool and reset finger opening come from the task registry (not a table of scenes)."""
    for name in registry.available_tasks():
        rec = registry.get_task(name)
        robot = FakeRobot(name, image_size=32)
        try:
            m = robot.m
            want_opening = rec.task_cls(m, rec.params).finger_opening()
            assert robot.task == rec.params and robot.finger_reset == pytest.approx(want_opening)
            assert m.nbody == assets.compile_scene(rec.task_cls.scene, rec.task_cls.tool).nbody
            s = robot.state()
            assert s["gripper_pos"] == pytest.approx(2 * want_opening, abs=1e-4)  # finger sum, metres
            np.testing.assert_allclose(s["pose"][:3], rec.params.reset_pose[:3], atol=2e-3)
            robot.start()
            time.sleep(0.5)
            assert np.linalg.norm(robot.state()["force"]) < 5.0  # held still in free space: no contact load
            st = robot.status()
            assert st["task"] == name and st["sim_time_s"] > 0 and set(rec.params.cameras) <= set(st["cameras"])
            assert robot.render(rec.params.cameras[0], 32, 32).shape == (32, 32, 3)
            # The held tool stops the fingers at its grasp opening (close_gripper's 0 included).
            assert robot.finger_min == (pytest.approx(want_opening) if rec.task_cls.tool else 0.0)
            robot.set_gripper(0.0)
            assert robot.finger_target == pytest.approx(robot.finger_min)
            robot.set_gripper(1.0)
            assert robot.finger_target == fr3.FINGER_MAX
        finally:
            robot.stop()


def test_unknown_or_unsimulated_task_is_one_line_exit_2(capsys, monkeypatch) -> None:
    allowed = "allowed: " + ", ".join(registry.available_tasks())
    with pytest.raises(ValueError, match=allowed):
        FakeRobot("nope")
    cases = [("nope", "unknown or unsimulated task 'nope'")]
    cases += [(t, "not simulated yet") for t in serl.TASK_PARAMS if t not in registry.available_tasks()]
    for task, why in cases:
        assert main(["--task", task, "--port", "0"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("fake-robot: error: --task: ") and why in err
        assert allowed in err
    assert main(["--port", "70000"]) == 2
    assert capsys.readouterr().err == "fake-robot: error: --port 70000 invalid; allowed: 0..65535\n"
    monkeypatch.setenv("SYMMGRID_ROBOT_TOKEN", "  ")  # the token from the environment is checked as --token
    assert main(["--port", "0", "--task", "nope"]) == 2
    assert capsys.readouterr().err == "fake-robot: error: $SYMMGRID_ROBOT_TOKEN must be printable and not blank\n"
