"""The fake robot's simulation in process: the shared flange-wrench readout (`envs.wrench`), SERL's server
quaternion convention, every registered task served from its registry scene (a held tool stops the
fingers), and the one-line refusal of an unknown or unsimulated task."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from symmgrid_mjx.envs import assets, registry
from symmgrid_mjx.envs.wrench import external_wrench
from symmgrid_mjx.fake_robot import FakeRobot, main
from symmgrid_mjx.fake_robot.sim import quat_as_serl_server
from symmgrid_mjx.robot import fr3


def test_quaternion_matches_scipy_from_matrix_as_serl_server_uses_it() -> None:
    """franka_server.py `_set_currpos`: `R.from_matrix(O_T_EE[:3, :3]).as_quat()`, sign included."""
    rots = Rotation.random(500, random_state=0)
    tool_down = Rotation.from_euler("xyz", np.stack([np.full(50, 3.11), np.full(50, 0.0147),
                                                     np.linspace(-0.55, 0.55, 50)], -1))
    for r in (*rots, *tool_down, *Rotation.from_euler("xyz", [[np.pi, 0, 0], [-3.14, 0, 0.1]])):
        m = r.as_matrix()
        np.testing.assert_allclose(quat_as_serl_server(m), Rotation.from_matrix(m).as_quat(), atol=1e-12)
    assert all(quat_as_serl_server(r.as_matrix())[0] > 0.9 for r in tool_down)  # x > 0: no flips near rx = pi


def _previous_env_formula(rot, f_s, t_s, mass, com_local, g):
    """envs/base.py's readout before the two copies were merged (the reference, bit for bit)."""
    mg = jnp.array([0.0, 0.0, -mass * g])
    com = rot @ jnp.asarray(com_local, jnp.float32)
    return -(rot @ f_s) - mg, -(rot @ t_s) - jnp.cross(com, mg)


def test_external_wrench_is_bit_identical_to_the_formula_it_replaced() -> None:
    rng = np.random.default_rng(0)
    mass, gravity = 1.2345678, np.array([0.0, 0.0, -9.81])
    com_local = rng.normal(size=3) * 0.05
    g = float(np.linalg.norm(gravity))
    previous = jax.jit(lambda r, f, t: _previous_env_formula(r, f, t, mass, com_local, g))
    shared = jax.jit(lambda r, f, t: external_wrench(f, t, r, mass, com_local, gravity))
    for _ in range(20):
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0].astype(np.float32)
        f_s, t_s = (rng.normal(size=3).astype(np.float32) * 20 for _ in range(2))
        want, got_jit = previous(rot, f_s, t_s), shared(rot, f_s, t_s)
        got_np = external_wrench(f_s, t_s, rot, mass, com_local, gravity)  # host arrays, not jitted
        for w, a, b in zip(want, got_jit, got_np, strict=True):
            assert a.dtype == jnp.float32 and a.shape == (3,)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(w))
            np.testing.assert_allclose(np.asarray(b), np.asarray(w), rtol=1e-6, atol=1e-5)


def test_external_wrench_removes_the_hand_weight_at_rest() -> None:
    """A still arm in free space: the flange sensor reads only the hand's weight, the readout ~0."""
    rec = registry.get_task("peg_insert")
    m = assets.compile_scene(rec.task_cls.scene, rec.task_cls.tool)
    ids = assets.ModelIds.from_model(m)
    d = mujoco.MjData(m)
    d.qpos[ids.arm_qpos] = fr3.Q_HOME
    mujoco.mj_forward(m, d)
    d.qfrc_applied[:] = d.qfrc_bias  # gravity compensated: no acceleration, a static load on the sensor
    mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-6
    f_s = d.sensordata[ids.force_adr : ids.force_adr + 3]
    t_s = d.sensordata[ids.torque_adr : ids.torque_adr + 3]
    assert np.linalg.norm(f_s) > 5.0  # the sensor does carry the weight
    rot = d.site_xmat[ids.flange_site].reshape(3, 3)
    force, torque = external_wrench(f_s, t_s, rot, ids.hand_subtree_mass, ids.hand_subtree_com_local,
                                    m.opt.gravity)
    assert np.abs(np.asarray(force)).max() < 1e-3 and np.abs(np.asarray(torque)).max() < 1e-3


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
            assert s["gripper_pos"] * fr3.FINGER_MAX == pytest.approx(want_opening, abs=1e-4)  # per finger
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
    with pytest.raises(ValueError, match="allowed: peg_insert, peg_reach"):
        FakeRobot("nope")
    for task, why in (("nope", "unknown or unsimulated task 'nope'"), ("cable_route", "not simulated yet")):
        assert main(["--task", task, "--port", "0"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("fake-robot: error: --task: ") and why in err
        assert "allowed: peg_insert, peg_reach" in err
    assert main(["--port", "70000"]) == 2
    assert capsys.readouterr().err == "fake-robot: error: --port 70000 invalid; allowed: 0..65535\n"
    monkeypatch.setenv("SYMMGRID_ROBOT_TOKEN", "  ")  # the token from the environment is checked as --token
    assert main(["--port", "0", "--task", "nope"]) == 2
    assert capsys.readouterr().err == "fake-robot: error: $SYMMGRID_ROBOT_TOKEN must be printable and not blank\n"
