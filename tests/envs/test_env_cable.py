"""Cable routing env: the scene under MJX-Warp and MuJoCo C, the cable's integrity under random actions,
the geometric reward, the scripted expert, the wrist images, the registry record, config errors."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.transform import Rotation as R

from symmgrid_mjx.envs import EnvConfig, assets, get_task, make_env
from symmgrid_mjx.envs.base import Env
from symmgrid_mjx.envs.experts import cable_route_expert
from symmgrid_mjx.envs.tasks import cable_route as cr
from symmgrid_mjx.robot import fr3, serl

TASK = serl.CABLE_ROUTE
WORLDS = 16  # state-only worlds under impl="c" (one compile serves every test below)


@pytest.fixture(scope="module")
def env():
    return make_env(EnvConfig(task="cable_route", impl="c", cameras=()), num_worlds=WORLDS)


@pytest.fixture(scope="module")
def fns(env):
    """Jitted (reset, step, cable nodes) over WORLDS worlds."""
    return (jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)),
            jax.jit(jax.vmap(env.task.cable_nodes)))


@pytest.fixture(scope="module")
def reset_state(fns):
    return fns[0](jax.random.split(jax.random.PRNGKey(0), WORLDS))


def _link_lengths(nodes: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(nodes, axis=-2), axis=-1)


def test_model_matches_the_task_constants_and_collides_only_where_needed(env):
    m = env.mj_model
    assert m.nv == 9 + 2 * cr.NUM_LINKS + 2  # arm + fingers, the cable's bending hinges, the two lips
    stub, link1 = m.geom("tool/cable_stub"), m.geom("tool/link1")
    assert stub.size[0] == pytest.approx(cr.CABLE_RADIUS) and stub.size[1] == pytest.approx(cr.STUB_HALF)
    assert link1.size[1] == pytest.approx(cr.LINK_LENGTH / 2)
    assert m.jnt_stiffness[m.joint("tool/bend3_y").id] == pytest.approx(cr.BEND_STIFFNESS)
    assert m.actuator("nut").biasprm[0] == pytest.approx(-cr.NUT_PULL)
    lip = m.geom("clip_lip_px")
    assert lip.size[0] == pytest.approx(cr.LIP_RADIUS) and lip.size[1] == pytest.approx(cr.SLOT_HALF_LENGTH)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    lip_in_clip = env.task.clip_rot.T @ (d.geom_xpos[lip.id] - env.task.seat)
    np.testing.assert_allclose(lip_in_clip, [cr.LIP_X, 0.0, cr.LIP_Z], atol=1e-6)
    wall = m.geom("clip_wall_px")
    assert env.task.clip_rot[:, 0] @ (d.geom_xpos[wall.id] - env.task.seat) - wall.size[0] == pytest.approx(
        cr.SLOT_HALF_WIDTH)
    # The cable touches the world (table, clip) and nothing of the hand nor itself.
    cable = [g for g in range(m.ngeom) if m.geom(g).name.startswith("tool/")]
    hand = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith("fr3_") and m.geom_contype[g]]
    assert len(cable) == cr.NUM_LINKS + 1 and hand

    def pair(a, b):
        return bool(m.geom_contype[a] & m.geom_conaffinity[b] or m.geom_contype[b] & m.geom_conaffinity[a])

    assert not any(pair(a, b) for a in cable for b in cable + hand)
    assert all(pair(c, m.geom(w).id) for c in cable for w in ("table", "clip_lip_px", "clip_wall_nx", "clip_base"))


@pytest.mark.slow
def test_scene_steps_under_warp_and_c(env, fns, reset_state):
    """Both physics paths: MJX-Warp (2 worlds, one step) and MuJoCo C (the module's env)."""
    warp = make_env(EnvConfig(task="cable_route", cameras=()), num_worlds=2)
    assert warp.backend == "mjx-warp" and env.backend == "mujoco-c"
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    act = jnp.zeros((2, 6)).at[:, 2].set(0.5)
    sw = jax.jit(jax.vmap(warp.step))(jax.jit(jax.vmap(warp.reset))(keys), act)  # jitted reset: 17 -> 7 s
    sc = fns[1](reset_state, jnp.zeros((WORLDS, 6)).at[:, 2].set(0.5))
    for s in (sw, sc):
        assert np.all(np.isfinite(np.asarray(s.pipeline_state.qpos)))
        assert np.all(np.isfinite(np.asarray(s.obs["state"])))
    # Same reset keys, same physics up to float32 and solver differences: the TCPs agree to a millimetre.
    np.testing.assert_allclose(np.asarray(sw.info["tcp_pose"][:, :3]), np.asarray(sc.info["tcp_pose"][:2, :3]),
                               atol=1e-3)


def test_reset_within_serl_bounds_with_the_cable_held(env, reset_state):
    s = reset_state
    tcp = np.asarray(s.info["tcp_pose"])
    np.testing.assert_allclose(tcp, np.asarray(s.info["reset_pose"]), atol=1e-5)
    assert np.all(np.abs(tcp[:, :2] - np.array(TASK.reset_pose[:2])) <= TASK.random_xy + 1e-3)
    drz = (R.from_quat(tcp[:, 3:]).as_euler("xyz")[:, 2] - TASK.target_pose[5] + np.pi) % (2 * np.pi) - np.pi
    assert np.all(np.abs(drz) <= TASK.random_rz + 1e-3) and np.abs(drz).max() > 0.1
    st = np.asarray(s.obs["state"])
    np.testing.assert_allclose(st[:, 0], 2 * cr.CABLE_RADIUS, atol=1e-4)  # closed on the 6 mm cable
    np.testing.assert_allclose(st[:, serl.STATE_SLICES["tcp_pose"]], 0.0, atol=1e-4)
    # The F/T reads the nut's pull on the cable (about 0.4 N), nothing else.
    f = np.linalg.norm(st[:, serl.STATE_SLICES["tcp_force"]], axis=1)
    assert np.all((f > 0.2) & (f < 0.8)), f
    # The reset bends the cable towards the guide: its free end points there.
    nodes = np.asarray(jax.vmap(env.task.cable_nodes)(s.pipeline_state))
    end_dir = nodes[:, -1] - nodes[:, -2]
    to_guide = env.task.guide - nodes[:, -1]
    cos = np.sum(end_dir * to_guide, 1) / np.linalg.norm(end_dir, axis=1) / np.linalg.norm(to_guide, axis=1)
    assert np.all(cos > 0.9), cos
    assert np.asarray(s.metrics["success"]).max() == 0.0 and np.asarray(s.metrics["goal_distance"]).min() > 0.05


def test_random_actions_keep_the_cable_finite_connected_and_contacts_bounded(env, fns, reset_state):
    """200 random steps in every world: finite, every link at its length, above the table, few contacts."""
    _, step, nodes_fn = fns
    s = jax.tree.map(jnp.copy, reset_state)
    key = jax.random.PRNGKey(1)
    lengths = []
    for t in range(200):
        key, k = jax.random.split(key)
        s = step(s, jax.random.uniform(k, (WORLDS, 6), minval=-1.0, maxval=1.0))
        if t % 10 == 9:
            n = np.asarray(nodes_fn(s.pipeline_state))
            assert np.all(np.isfinite(n)), t
            assert n[..., 2].min() > cr.CABLE_RADIUS - 1e-3, t  # never through the table
            lengths.append(_link_lengths(n))
    qpos = np.asarray(s.pipeline_state.qpos)
    assert np.all(np.isfinite(qpos)) and np.all(np.isfinite(np.asarray(s.obs["state"])))
    ln = np.stack(lengths)
    np.testing.assert_allclose(ln[..., 0], cr.STUB_HALF, atol=1e-4)
    np.testing.assert_allclose(ln[..., 1:], cr.LINK_LENGTH, atol=1e-4)
    m = env.mj_model
    d = mujoco.MjData(m)
    for w in range(WORLDS):
        d.qpos[:] = qpos[w]
        mujoco.mj_forward(m, d)
        assert d.ncon <= env.config.max_contacts_per_world, (w, d.ncon)


def test_reward_one_when_seated_by_hand_zero_above_or_beside(env):
    """IK to SERL's target pose with the cable straight (set qpos): seated; 2 cm or 5 mm higher, or 6 mm across
    the slot: not. The hooks read only kinematics, computed here by MuJoCo on the host."""
    target7 = serl.pose6_to_pose7(jnp.asarray(TASK.target_pose, jnp.float32))
    rot = serl.quat_xyzw_to_mat(target7[3:])
    ik = jax.jit(lambda p, q: fr3.ik(p, rot, q, iters=200))
    q0 = ik(target7[:3], jnp.asarray(env.q_reset))
    m = env.mj_model
    task = env.task
    hooks = jax.jit(lambda d: (task.reward(d, env.tcp_pose7(d), {})["success"], task.privileged(d)["cable_at_clip"],
                               task.goal_distance(d, env.tcp_pose7(d), {})))

    def at(offset):
        d = env.nominal_reset_data()
        d.qpos[env.ids.arm_qpos] = np.asarray(ik(target7[:3] + offset, q0))
        d.qpos[env.task.bend_z_qpos] = d.qpos[env.task.bend_y_qpos] = 0.0  # straight along the TCP's x
        mujoco.mj_kinematics(m, d)
        return hooks(mjx.put_data(m, d, impl="jax"))

    r, x, gd = at(jnp.zeros(3))
    assert float(r) == 1.0
    np.testing.assert_allclose(np.asarray(x), 0.0, atol=2e-4)  # on the clip's seat (the scene is built so)
    assert float(gd) < 1e-3
    across = jnp.asarray(env.task.clip_rot[:, 0])
    for off in (jnp.array([0.0, 0.0, 0.02]), jnp.array([0.0, 0.0, 0.005]), 0.006 * across):
        assert float(at(off)[0]) == 0.0, off


def test_expert_routes_the_cable(env, fns):
    """The registry's expert seats the cable in every world (all 16, random resets) within 60 steps."""
    reset, step, _ = fns
    rec = get_task("cable_route")
    assert rec.expert is cable_route_expert and rec.params == TASK and rec.task_cls is cr.CableRouteTask
    expert = jax.jit(jax.vmap(lambda info, k: rec.expert(info, k, 0.05)))
    s = reset(jax.random.split(jax.random.PRNGKey(7), WORLDS))
    first = np.full(WORLDS, -1)
    key = jax.random.PRNGKey(3)
    for t in range(60):
        key, k = jax.random.split(key)
        s = step(s, expert(s.info, jax.random.split(k, WORLDS)))
        succ = np.asarray(s.metrics["success"]) > 0
        assert np.all(np.asarray(s.done)[succ] == 1.0)
        first[(first < 0) & succ] = t
        if np.all(first >= 0):
            break
    assert np.all(first >= 0), first
    assert np.asarray(s.metrics["goal_distance"])[succ].max() < 2e-3


@pytest.mark.slow
def test_images_change_when_the_arm_moves(c_rendered):
    be = c_rendered("cable_route")  # 32^2, impl="c" (test_env_tasks' compiled env)
    assert be.env.observation_size == {"state": (19,), "wrist_1": (32, 32, 3), "wrist_2": (32, 32, 3)}
    s = be.reset(jax.random.PRNGKey(0))
    img0 = {c: np.asarray(s.obs[c]).astype(int) for c in ("wrist_1", "wrist_2")}
    assert all(v.std() > 5 for v in img0.values())  # fingers, cable, table: not blank
    for i in range(4):
        s = be.step(s, jnp.zeros((be.num_worlds, 6)).at[:, 2].set(1.0), jax.random.PRNGKey(i))  # EE +z: down
    for c in ("wrist_1", "wrist_2"):
        assert np.abs(np.asarray(s.obs[c]).astype(int) - img0[c]).mean() > 1.0, c


def test_task_config_errors_are_one_line():
    m_peg = assets.compile_scene("peg_insert", "peg_insert_tool")
    m = assets.compile_scene("cable_route", "cable_route_tool")
    moved = dataclasses.replace(TASK, target_pose=(0.47,) + TASK.target_pose[1:])
    turned = dataclasses.replace(TASK, target_pose=TASK.target_pose[:5] + (1.7,))
    cases = [
        (lambda: cr.CableRouteTask(m_peg, TASK), r"cable_route: the model has no 'tool/bend1_z'; allowed: the scene"),
        (lambda: cr.CableRouteTask(m, moved), r"puts the cable 9.4 mm and 0.000 rad off the clip's seat; allowed"),
        (lambda: cr.CableRouteTask(m, turned), r"rad off the clip's seat; allowed: within 1 mm and 0.01 rad"),
        (lambda: Env(EnvConfig(task="cable_route", cameras=()), cr.CableRouteTask, params=serl.PEG_INSERT),
         r"params.name='peg_insert' is invalid; allowed: the config's task 'cable_route'"),
        (lambda: EnvConfig(task="cable_route", impl="jax"), r"impl='jax' cannot render cameras"),
        (lambda: get_task("cable"), r"unknown or unsimulated task 'cable'; allowed: cable_route, object_relocation"),
    ]
    for fn, match in cases:
        with pytest.raises(ValueError, match=match) as e:
            fn()
        assert "\n" not in str(e.value)
