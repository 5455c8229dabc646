"""Sim-to-fake-robot parity: the MJX env (`impl="c"`, MuJoCo C physics on the CPU) and the fake robot in
lockstep, driven through `RealFrankaEnv` over HTTP, from the same reset state with the same actions, give
the same observations: `state` within 1e-4 (pose, velocity, the wrench in the TCP frame, the gripper
reading) and the same camera images. Both control each task with its own SERL parameter set and start
from the reset joints of the orientation SERL's reset commands."""

from __future__ import annotations

import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.envs import EnvConfig, registry
from symmgrid_mjx.envs.base import CONTROLLERS, BatchedEnv, controller_params
from symmgrid_mjx.fake_robot import FakeRobot, serve
from symmgrid_mjx.hardware.client import FrankaClient
from symmgrid_mjx.hardware.real_env import RealFrankaEnv
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl
from symmgrid_mjx.robot.update_param import impedance_from_serl, impedance_to_serl

SIZE = 32
STEPS = 8
STATE_ATOL = 1e-4
# The images after steps: the env's physics state is float32 between substeps, the fake's float64, so a
# silhouette may move by a fraction of a pixel; at the reset state the inputs are equal and so are the images.
IMAGE_MEAN_ATOL, IMAGE_DIFF_FRACTION = 0.5, 0.02


@pytest.fixture(scope="module", params=["peg_insert", "cable_route"])
def rig(request):
    """(task, the env's BatchedEnv of one world, the lockstep FakeRobot, RealFrankaEnv on its server)."""
    task = request.param
    env = registry.make_env(EnvConfig(task=task, image_size=SIZE, impl="c"), num_worlds=1)
    robot = FakeRobot(task, image_size=SIZE, lockstep=True)
    server = serve(robot, port=0)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    host, port = server.server_address[:2]
    reward = None if task == "peg_insert" else (lambda obs: 0.0)  # cable: a classifier in SERL
    renv = RealFrankaEnv(FrankaClient(f"http://{host}:{port}/", timeout=30.0), task, image_size=SIZE,
                         sleep=lambda s: None, reward_fn=reward)
    yield task, BatchedEnv(env), robot, renv
    server.shutdown()
    server.server_close()
    robot.stop()


def _image_close(got: np.ndarray, want: np.ndarray) -> None:
    diff = np.abs(got.astype(int) - want.astype(int))
    assert got.shape == want.shape == (SIZE, SIZE, 3)
    assert diff.mean() < IMAGE_MEAN_ATOL and (diff.max(-1) > 0).mean() < IMAGE_DIFF_FRACTION, diff.mean()


@pytest.mark.slow
def test_same_actions_from_the_same_reset_give_the_same_observations(rig) -> None:
    task, benv, robot, renv = rig
    state = benv.reset(jax.random.PRNGKey(3))
    # SERL's reset on the fake robot (lockstep: every waypoint one policy period), then the fake robot is
    # placed at the env's reset state and the RelativeFrame origin re-measured there.
    renv.reset(seed=0)
    assert robot.status()["lockstep"] and robot.status()["params"] == impedance_to_serl(benv.env.impedance)
    d = state.pipeline_state
    robot.set_state(d.qpos[0], d.qvel[0], d.qacc_warmstart[0])
    reading = renv.client.get_state()
    renv.reset_pose7, renv.last_state = reading.pose.copy(), reading
    fake0 = serl.flat_state(*(np.asarray(getattr(reading, k), np.float32)
                              for k in ("pose", "vel", "force", "torque", "gripper_pos")), reading.pose)
    np.testing.assert_allclose(np.asarray(fake0), np.asarray(state.obs["state"][0]), atol=STATE_ATOL, rtol=0)
    for cam in benv.env.cameras:  # the same physics state in: the very training image out
        got = renv.cameras[cam].read()[..., ::-1]  # /getimage's PNG as the real env reads it (BGR)
        np.testing.assert_array_equal(got, np.asarray(state.obs[cam][0]))

    actions = np.random.default_rng(0).uniform(-0.8, 0.8, (STEPS, benv.env.action_size)).astype(np.float32)
    force_seen, speed_seen = 0.0, 0.0
    for k, a in enumerate(actions):
        state = benv.step(state, jnp.asarray(a[None]), jax.random.PRNGKey(100 + k))
        obs, _, _, _, info = renv.step(a)
        sim = np.asarray(state.obs["state"][0])
        np.testing.assert_allclose(obs["state"], sim, atol=STATE_ATOL, rtol=0, err_msg=f"step {k}")
        for cam in benv.env.cameras:
            _image_close(obs[cam], np.asarray(state.obs[cam][0]))
        force_seen = max(force_seen, float(np.abs(sim[serl.STATE_SLICES["tcp_force"]]).max()))
        speed_seen = max(speed_seen, float(np.abs(sim[serl.STATE_SLICES["tcp_vel"]]).max()))
        assert float(state.done[0]) == 0.0 and not info["gripper_toggled"]
    # The comparison covered a moving arm and a non-zero wrench (the hand's inertia, in the TCP frame).
    assert speed_seen > 0.02 and force_seen > 0.05, (speed_seen, force_seen)
    want_grip = 2 * robot.finger_reset  # the Franka hand's finger sum (m) on the held tool
    assert obs["state"][0] == pytest.approx(want_grip, abs=1e-5)


@pytest.mark.parametrize("task", ["peg_insert", "cable_route"])
def test_env_and_fake_robot_start_at_the_commanded_reset_orientation(task: str) -> None:
    """q_reset (IK seed, nullspace target, the fake's start and joint reset) is the IK of the pose SERL's
    reset sends (`serl.serl_reset_pose7`: euler_2_quat's ry flip), not of the config's Euler angles."""
    env = registry.make_env(EnvConfig(task=task, impl="jax", cameras=()))
    robot = FakeRobot(task, image_size=SIZE)
    p = serl.get_task_params(task)
    want = np.asarray(serl.quat_xyzw_to_mat(serl.serl_reset_pose7(jnp.asarray(p.reset_pose, jnp.float32))[3:]))
    unflipped = np.asarray(serl.euler_xyz_to_mat(jnp.asarray(p.reset_pose[3:], jnp.float32)))
    np.testing.assert_allclose(robot.q_reset, env.q_reset, atol=1e-6)
    pos, rot = (np.asarray(x) for x in fr3.tcp_fk(jnp.asarray(env.q_reset, jnp.float32)))
    np.testing.assert_allclose(pos, p.reset_pose[:3], atol=1e-4)
    np.testing.assert_allclose(rot, want, atol=1e-4)
    assert np.abs(rot - unflipped).max() > 0.01  # the flip is visible (2 * ry = 0.03 rad)


def test_each_task_simulates_its_own_serl_parameter_sets() -> None:
    """`EnvConfig.controller` names the task's own COMPLIANCE_PARAM / PRECISION_PARAM, as RealFrankaEnv sends
    them (the same mapping of SERL names as the robot client's); peg's equal the controller's presets."""
    for p in serl.TASK_PARAMS.values():
        for name, body in (("compliance", p.compliance_param), ("precision", p.precision_param)):
            assert controller_params(name, p) == impedance_from_serl(dict(body), ctl.ImpedanceParams())
        assert controller_params("default", p) == ctl.ImpedanceParams()
    assert controller_params("compliance", serl.PEG_INSERT) == ctl.COMPLIANCE
    assert controller_params("precision", serl.PEG_INSERT) == ctl.PRECISION
    cable = controller_params("compliance", serl.CABLE_ROUTE)
    assert cable != ctl.COMPLIANCE and cable.translational_clip == (0.005,) * 3
    assert set(CONTROLLERS) == {"compliance", "precision", "default"}
    with pytest.raises(ValueError, match=r"^controller='stiff' is invalid; allowed: compliance, precision, default$"):
        controller_params("stiff", serl.PEG_INSERT)
    # The robot's names and ranges (robot.update_param): a body the real controller refuses, the task's params
    # refuse already (so neither the sim nor the robot client ever sees it).
    for (key, v), why in [(("translational_clip_xy", 0.004), r'unknown parameter "translational_clip_xy"; allowed: '),
                          (("filter_per_ms", 0.5), r'unknown parameter "filter_per_ms"; allowed: '),
                          (("translational_stiffness", 7000.0),
                           r"parameter 'translational_stiffness'=7000 out of range; allowed: 0\.\.6000 ")]:
        body = ((key, v),)
        with pytest.raises(ValueError, match=rf"^precision_param: {why}") as e:
            controller_params("precision", dataclasses.replace(serl.PEG_INSERT, precision_param=body))
        assert "\n" not in str(e.value)
