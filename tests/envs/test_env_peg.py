"""Peg-insertion env: reset bounds, reward, SERL spec, cameras (and which render terms are compiled
out), expert, retracing, config errors."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.transform import Rotation as R

from symmgrid_mjx.envs import EnvConfig, get_task, make_env
from symmgrid_mjx.envs.experts import peg_insert_expert
from symmgrid_mjx.envs.render import camera_clearance, render_features
from symmgrid_mjx.envs.tasks.peg_insert import PEG_RADIUS
from symmgrid_mjx.robot import fr3, serl

NUM_WORLDS = 4  # matches conftest.NUM_WORLDS

TASK = serl.PEG_INSERT


def test_reset_poses_within_bounds(peg_batched):
    for seed in range(3):
        s = peg_batched.reset(jax.random.PRNGKey(seed))
        tcp = np.asarray(s.info["tcp_pose"])
        reset = np.asarray(s.info["reset_pose"])
        np.testing.assert_allclose(tcp, reset, atol=1e-5)
        dxy = tcp[:, :2] - np.array(TASK.reset_pose[:2])
        assert np.all(np.abs(dxy) <= TASK.random_xy + 1e-3)
        assert np.abs(tcp[:, 2] - TASK.reset_pose[2]).max() < 1e-3
        e = R.from_quat(tcp[:, 3:]).as_euler("xyz")
        drz = (e[:, 2] - TASK.target_pose[5] + np.pi) % (2 * np.pi) - np.pi
        assert np.all(np.abs(drz) <= TASK.random_rz + 1e-3)
        assert np.all(tcp[:, :3] >= np.array(TASK.box_low[:3]) - 1e-3)
        assert np.all(tcp[:, :3] <= np.array(TASK.box_high[:3]) + 1e-3)
        gd = np.asarray(s.metrics["goal_distance"])  # the TCP's distance to SERL's target position
        np.testing.assert_allclose(gd, np.linalg.norm(tcp[:, :3] - np.array(TASK.target_pose[:3]), axis=1),
                                   atol=1e-5)
        assert gd.min() >= TASK.reset_z_offset - 1e-3
        # goal_angle: the largest |euler| error SERL's reward thresholds; the reset's yaw draw shows in it
        ang = np.abs(np.abs(e) - np.array(TASK.target_pose[3:])).max(1)
        np.testing.assert_allclose(np.asarray(s.metrics["goal_angle"]), ang, atol=1e-4)
        assert np.all(np.asarray(s.metrics["goal_angle"]) >= np.abs(drz) - 0.03)
        # RelativeFrame: the reset observation is the identity pose, and the arm is at rest.
        st = np.asarray(s.obs["state"])
        np.testing.assert_allclose(st[:, serl.STATE_SLICES["tcp_pose"]], 0.0, atol=1e-4)
        assert np.abs(st[:, serl.STATE_SLICES["tcp_force"]]).max() < 0.5
    assert np.unique(np.round(tcp[:, 0], 4)).size == NUM_WORLDS  # worlds are randomised independently


def test_reward_one_when_seated_zero_off(peg_env):
    """Construct a seated state (IK to TARGET_POSE) and one 2 cm above it; run the task's reward."""
    target7 = serl.pose6_to_pose7(jnp.asarray(TASK.target_pose, jnp.float32))
    q = fr3.ik(target7[:3], serl.quat_xyzw_to_mat(target7[3:]), jnp.asarray(peg_env.q_reset), iters=200)

    def reward_at(dz):
        def one(_):
            d, info = peg_env.physics_reset(jax.random.PRNGKey(0))
            pos = target7[:3].at[2].add(dz)
            qq = fr3.ik(pos, serl.quat_xyzw_to_mat(target7[3:]), q, iters=100)
            d = d.replace(qpos=d.qpos.at[peg_env.ids.arm_qpos].set(qq))
            d = mjx.forward(peg_env.mx, d)
            terms = peg_env.task.reward(d, peg_env.tcp_pose7(d), info)
            return terms["success"], peg_env.task.privileged(d)["peg_depth_to_go"]
        return jax.jit(jax.vmap(one))(jnp.arange(NUM_WORLDS))

    r_on, depth_on = reward_at(0.0)
    r_off, _ = reward_at(0.02)
    assert np.all(np.asarray(r_on) == 1.0) and np.all(np.asarray(r_off) == 0.0)
    assert np.abs(np.asarray(depth_on)).max() < 1e-3  # seated: the peg tip is at the hole bottom


def test_spec_matches_serl_layout(peg_env, peg_reset_state):
    assert peg_env.action_size == 6 == TASK.action_dim
    assert peg_env.observation_size == {"state": (19,), "wrist_1": (32, 32, 3), "wrist_2": (32, 32, 3)}
    obs = peg_reset_state.obs
    assert set(obs) == {"state", "wrist_1", "wrist_2"}
    assert obs["state"].shape == (NUM_WORLDS, 19) and obs["state"].dtype == jnp.float32
    for cam in ("wrist_1", "wrist_2"):
        assert obs[cam].shape == (NUM_WORLDS, 32, 32, 3) and obs[cam].dtype == jnp.uint8
    # gripper_pose is the Franka hand's finger-position sum (m): closed on the 2 cm peg = its width.
    np.testing.assert_allclose(np.asarray(obs["state"][:, 0]), 2 * PEG_RADIUS, atol=1e-4)
    assert peg_reset_state.info["reset_pose"].shape == (NUM_WORLDS, 7)


def test_images_change_when_the_arm_moves_and_state_follows_action(peg_batched, peg_reset_state):
    s0 = jax.tree.map(jnp.copy, peg_reset_state)
    s = s0
    a = jnp.zeros((NUM_WORLDS, 6)).at[:, 0].set(1.0)
    img0 = np.asarray(s0.obs["wrist_1"]).astype(int)
    x0 = np.asarray(s0.info["tcp_pose"][:, 0])
    for i in range(4):
        s = peg_batched.step(s, a, jax.random.PRNGKey(i))
    img1 = np.asarray(s.obs["wrist_1"]).astype(int)
    assert np.abs(img1 - img0).mean() > 1.0
    # EE-frame +x at the reset orientation (rx ~ pi) is base +x: the TCP moved forward (up to the box).
    x1 = np.asarray(s.info["tcp_pose"][:, 0])
    assert np.all((x1 - x0 > 0.005) | (x1 > TASK.box_high[0] - 0.002))
    assert np.all(np.asarray(s.obs["state"][:, serl.TCP_X_INDEX]) > 0.003)


def test_camera_orientation_matches_mujoco_renderer(peg_env, peg_reset_state):
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    import mujoco

    m = peg_env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(peg_reset_state.pipeline_state.qpos[0])
    mujoco.mj_forward(m, d)
    with mujoco.Renderer(m, 32, 32) as r:
        for cam in ("wrist_1", "wrist_2"):
            r.update_scene(d, camera=cam)
            ref = r.render().astype(float)
            img = np.asarray(peg_reset_state.obs[cam][0]).astype(float)
            err = np.abs(img - ref).mean()
            assert err < 8.0, (cam, err)
            assert err < 0.5 * np.abs(img[::-1] - ref).mean()  # an up/down flip would be far worse


def test_render_features_follow_the_model(peg_env):
    assert peg_env.render_features == {k: False for k in peg_env.render_features}  # the peg scene: nothing to shade
    xml = """<mujoco><asset><texture name="t" type="2d" builtin="checker" width="8" height="8"/>
      <material name="m" texture="t" emission="0.3"/></asset><visual><headlight specular="0 0 0"/></visual>
      <worldbody><light pos="0 0 1" specular="0.2 0.2 0.2" ambient="0.1 0.1 0.1"/>
      <geom type="box" size="1 1 1" material="m"/></worldbody></mujoco>"""
    f = render_features(mujoco.MjModel.from_xml_string(xml))
    assert f == {"use_textures": True, "enable_emission": True, "enable_specular": True,
                 "enable_per_light_ambient": True, "enable_backface_culling": True}
    bare = mujoco.MjModel.from_xml_string(xml.replace('specular="0.2 0.2 0.2" ambient="0.1 0.1 0.1"', ""))
    assert not render_features(bare)["enable_per_light_ambient"]  # MuJoCo's light default: ambient 0
    assert render_features(bare)["enable_specular"]  # ... but specular 0.3


def test_backface_culling_is_compiled_out_only_for_cameras_outside_every_geom():
    def model(cam_z: float, geom: str = '<geom type="box" size="0.1 0.1 0.1"/>') -> tuple:
        m = mujoco.MjModel.from_xml_string(f"""<mujoco><worldbody><geom type="plane" size="1 1 0.1"/>
          <body pos="0 0 0.5">{geom}</body><camera name="c" pos="0 0 {cam_z}"/></worldbody></mujoco>""")
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        return m, d

    m, d = model(0.7)  # 0.1 m above the box's top face at z = 0.6
    assert camera_clearance(m, d) == pytest.approx(0.1)
    assert render_features(m, d)["enable_backface_culling"] is False
    assert render_features(m)["enable_backface_culling"] is True  # no pose given: keep culling
    for z in (0.55, 0.605, -0.2):  # inside the box, within the 1 cm margin, below the table plane
        m, d = model(z)
        assert render_features(m, d)["enable_backface_culling"] is True, z
    m, d = model(0.65, '<geom type="capsule" size="0.05 0.1"/>')  # the capsule's cap tops out at 0.65
    assert camera_clearance(m, d) == pytest.approx(0.0, abs=1e-9)
    m, d = model(0.7, '<geom type="ellipsoid" size="0.1 0.1 0.1"/>')  # a type the check does not know
    assert camera_clearance(m, d) == -np.inf and render_features(m, d)["enable_backface_culling"] is True


def test_expert_succeeds_on_a_small_batch(peg_batched):
    s = peg_batched.reset(jax.random.PRNGKey(7))
    expert = jax.jit(jax.vmap(lambda info, k: peg_insert_expert(info, k)))
    first_success = np.full(NUM_WORLDS, -1)
    key = jax.random.PRNGKey(1)
    for t in range(TASK.max_episode_steps):
        key, k1, k2 = jax.random.split(key, 3)
        s = peg_batched.step(s, expert(s.info, jax.random.split(k1, NUM_WORLDS)), k2)
        succ = np.asarray(s.metrics["success"]) > 0
        first_success[(first_success < 0) & succ] = t
        if np.all(first_success >= 0):
            break
    assert np.all(first_success >= 0), first_success
    assert np.all(np.asarray(s.done)[succ] == 1.0)
    lim = np.linalg.norm(np.asarray(serl.REWARD_THRESHOLD[:3]))  # success bounds each xyz error
    assert np.all(np.asarray(s.metrics["goal_distance"])[succ] < lim)
    assert np.all(np.asarray(s.metrics["goal_angle"])[succ] < serl.REWARD_THRESHOLD[3])


def test_no_recompilation_across_steps(peg_batched):
    s = peg_batched.step(peg_batched.reset(jax.random.PRNGKey(0)), jnp.zeros((NUM_WORLDS, 6)), jax.random.PRNGKey(9))
    traced = peg_batched.trace_count  # reset and step have been traced (here or by an earlier test)
    for i in range(3):
        s = peg_batched.step(s, jnp.zeros((NUM_WORLDS, 6)) + 0.1 * i, jax.random.PRNGKey(i))
    s = peg_batched.reset(jax.random.PRNGKey(1))
    assert peg_batched.trace_count == traced  # new actions, keys and states: no retrace


def test_delayed_auto_reset_marks_the_reset_step(peg_batched):
    s = peg_batched.reset(jax.random.PRNGKey(3))
    s = s.replace(done=s.done.at[0].set(1.0))  # pretend world 0 just ended its episode
    s2 = peg_batched.step(s, jnp.zeros((NUM_WORLDS, 6)), jax.random.PRNGKey(4))
    assert np.asarray(s2.info["reset_step"]).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert int(s2.info["step_count"][0]) == 0 and int(s2.info["step_count"][1]) == 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"image_size": -1}, r"image_size=-1 is invalid; allowed: an integer in \[8, 1024\]"),
        ({"task": "peg"}, r"unknown task .peg.; allowed: cable_route, object_relocation, peg_insert, peg_reach"),
        ({"impl": "cuda"}, r"impl='cuda' is invalid; allowed: warp, jax, c"),
        ({"substeps": 10}, r"physics_dt \* substeps = 0.05 s; allowed: exactly the 0.1 s"),
        ({"cameras": ("side",)}, r"camera 'side' is invalid"),
        ({"controller": "stiff"}, r"controller='stiff' is invalid"),
        ({"impl": "jax"}, r"impl='jax' cannot render cameras"),
        ({"max_contacts_per_world": 0}, r"max_contacts_per_world=0 is invalid; allowed: a positive integer"),
        ({"randomize_reset": 1}, r"randomize_reset=1 is invalid; allowed: True, False"),
        ({"cameras": "wrist_1"}, r"cameras='wrist_1' is invalid; allowed: None or a tuple of wrist_1"),
    ],
)
def test_bad_configs_give_one_line_errors(kwargs, match):
    with pytest.raises(ValueError, match=match) as e:
        EnvConfig(**kwargs)
    assert "\n" not in str(e.value)


def test_unsimulated_task_and_bad_world_count():
    with pytest.raises(ValueError, match=r"'bin'; allowed: cable_route, object_relocation, peg_insert, peg_reach$"):
        get_task("bin")
    with pytest.raises(ValueError, match="num_worlds=0 is invalid"):
        make_env(EnvConfig(cameras=()), num_worlds=0)


def test_solver_limit_prints_muted_unless_asked(peg_env):
    """Iteration-limit prints (one per world and substep) are off by default; overflow prints stay on."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    flags = OverflowType(int(peg_env.mx.opt._impl.warn_overflow))
    assert not flags & (OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    assert flags & OverflowType.NARROWPHASE and flags & OverflowType.NEFC
    loud = make_env(EnvConfig(task="peg_insert", cameras=(), warn_solver_limits=True), num_worlds=1)
    assert OverflowType(int(loud.mx.opt._impl.warn_overflow)) & OverflowType.LS_ITERATIONS
