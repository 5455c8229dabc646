"""Object relocation env: the scene under MJX-Warp and MuJoCo C, the ball under random actions, the privileged
success and the gripper penalty, the scripted expert both ways, reset-free starts (the ball kept, the direction
flipped after a success), the images, the demos of both directions, config errors."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from symmgrid_mjx.envs import BatchedEnv, EnvConfig, assets, get_task, make_env
from symmgrid_mjx.envs import demos as dm
from symmgrid_mjx.envs.base import Env
from symmgrid_mjx.envs.experts import object_relocation_expert
from symmgrid_mjx.envs.tasks import object_relocation as orl
from symmgrid_mjx.robot import fr3, serl

TASK = serl.OBJECT_RELOCATION
WORLDS = 4  # state-only worlds under impl="c"; trays 0, 1, 0, 1 (forward, backward, ...)
TRAYS = jnp.arange(WORLDS) % 2


@pytest.fixture(scope="module")
def env():
    return make_env(EnvConfig(task="object_relocation", impl="c", cameras=()), num_worlds=WORLDS)


@pytest.fixture(scope="module")
def fns(env):
    """Jitted over WORLDS worlds: reset (keys, trays), step, reset_keep_objects, the expert (noise 0.05)."""
    rec = get_task("object_relocation")
    return (jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)), jax.jit(jax.vmap(env.reset_keep_objects)),
            jax.jit(jax.vmap(lambda info, k: rec.expert(info, k, 0.05))))


@pytest.fixture(scope="module")
def reset_state(fns):
    return fns[0](jax.random.split(jax.random.PRNGKey(0), WORLDS), TRAYS)


def _run_expert(fns, s, key, steps=80):
    """The expert until every world succeeded: (state then, first success step (WORLDS,), rewards (T, WORLDS),
    toggles (T, WORLDS), successes (T, WORLDS), ball_lifted (T, WORLDS)); the state is the one where all
    succeed (success persists: the ball stays put)."""
    _, step, _, expert = fns
    first, rewards, toggles, successes, lifted = np.full(WORLDS, -1), [], [], [], []
    for t in range(steps):
        key, k = jax.random.split(key)
        s = step(s, expert(s.info, jax.random.split(k, WORLDS)))
        rewards.append(np.asarray(s.reward))
        toggles.append(np.asarray(s.info["gripper_toggled"]))
        succ = np.asarray(s.metrics["success"]) > 0
        successes.append(succ)
        lifted.append(np.asarray(s.metrics["ball_lifted"]))
        assert np.all(np.asarray(s.done)[succ] == 1.0)
        first[(first < 0) & succ] = t
        if np.all(first >= 0):
            break
    return s, first, np.stack(rewards), np.stack(toggles), np.stack(successes), np.stack(lifted)


@pytest.fixture(scope="module")
def expert_runs(fns, reset_state):
    """Forward/backward expert episodes, then reset-free starts from their successes and the next episodes."""
    s1, first1, r1, g1, ok1, up1 = _run_expert(fns, jax.tree.map(jnp.copy, reset_state), jax.random.PRNGKey(3))
    s2 = fns[2](jax.random.split(jax.random.PRNGKey(4), WORLDS), s1)
    s3, first3, *_ = _run_expert(fns, s2, jax.random.PRNGKey(5))
    return {"end": s1, "first": first1, "rewards": r1, "toggles": g1, "successes": ok1, "lifted": up1, "reset_free": s2,
            "end2": s3, "first2": first3}


def test_model_matches_the_task_constants_and_cameras(env):
    m = env.mj_model
    assert m.nv == 9 + 6 and m.nq == 9 + 7  # arm, fingers, the ball's free joint
    ball = m.geom("ball")
    assert ball.size[0] == pytest.approx(orl.BALL_RADIUS) and m.geom_priority[ball.id] > 0
    assert m.geom_solref[ball.id][0] >= 2 * env.config.physics_dt  # soft, and stable at the step
    d = env.nominal_reset_data()
    for k in range(orl.NUM_TRAYS):
        floor, wall = m.geom(f"tray{k}_floor"), m.geom(f"tray{k}_wall_px")
        assert d.geom_xpos[floor.id][2] + floor.size[2] == pytest.approx(orl.FLOOR_Z)
        assert wall.size[2] * 2 == pytest.approx(orl.WALL_HEIGHT)
        inner = d.geom_xpos[wall.id][0] - wall.size[0] - env.task.tray_centres[k, 0]
        assert inner == pytest.approx(orl.TRAY_INNER_HALF[0])
    # SERL's inner safety box covers the two inner walls: the TCP stays above them.
    lo = np.asarray(TASK.target_pose[:3]) + np.asarray(TASK.inner_box_low_offset)
    hi = np.asarray(TASK.target_pose[:3]) + np.asarray(TASK.inner_box_high_offset)
    for name in ("tray0_wall_ny", "tray1_wall_py"):
        y, half = d.geom_xpos[m.geom(name).id][1], m.geom(name).size[1]
        assert lo[1] - 1e-9 <= y - half and y + half <= hi[1] + 1e-9 and orl.FLOOR_Z + orl.WALL_HEIGHT <= hi[2] - 0.01
    # The ball rests in tray 0 under the reset TCP; the fingers close along the world's y (turned by pi/2 from
    # SERL's yaw) and the one wrist camera sits behind the hand; no wrist_2.
    assert np.asarray(env.task.in_tray(jnp.asarray(d.xpos[m.body("ball").id]))).tolist() == [True, False]
    axis = d.xaxis[m.joint("fr3_finger_joint1").id]
    assert abs(axis[1]) > 0.99
    cam = d.cam_xpos[m.camera("wrist_1").id] - d.site_xpos[m.site("tcp").id]
    assert cam[0] < -0.06 and abs(cam[1]) < 0.01
    assert sorted(m.camera(i).name for i in range(m.ncam)) == ["front", "wrist_1"]
    assert sorted(m.camera(i).name for i in range(m.ncam)) == sorted(TASK.cameras)


def test_reset_on_either_tray(env, reset_state):
    s = reset_state
    tcp = np.asarray(s.info["tcp_pose"])
    assert np.asarray(s.info["task_id"]).tolist() == [0, 1, 0, 1]
    for w in range(WORLDS):
        want = np.asarray(serl.serl_reset_pose7(jnp.asarray(TASK.tray_reset_pose(w % 2), jnp.float32)))
        np.testing.assert_allclose(tcp[w, :3], want[:3], atol=2e-3)
    ball = np.asarray(s.info["ball_pos"])
    np.testing.assert_array_less(np.abs(ball[:, :2] - env.task.tray_centres[np.arange(WORLDS) % 2, :2]),
                                 orl.RESET_NOISE + 1e-6)
    assert np.asarray(s.info["finger_gap"]).min() == pytest.approx(2 * fr3.FINGER_MAX, abs=1e-4)  # open
    assert np.asarray(s.metrics["success"]).max() == 0.0 and np.asarray(s.metrics["goal_distance"]).min() > 0.18


def test_random_actions_keep_the_ball_finite_and_contacts_bounded(env, fns, reset_state):
    """100 random 7-D steps in every world: finite, the ball never through a floor, few contacts, and the reward
    only ever success minus the penalty for a toggle."""
    step = fns[1]
    s = jax.tree.map(jnp.copy, reset_state)
    key = jax.random.PRNGKey(1)
    toggles = 0.0
    for t in range(100):
        key, k = jax.random.split(key)
        s = step(s, jax.random.uniform(k, (WORLDS, 7), minval=-1.0, maxval=1.0))
        ball = np.asarray(s.info["ball_pos"])
        assert np.all(np.isfinite(ball)) and ball[:, 2].min() > orl.BALL_RADIUS - 2e-3, t
        r, g = np.asarray(s.reward), np.asarray(s.info["gripper_toggled"])
        np.testing.assert_allclose(r, np.asarray(s.metrics["success"]) - TASK.gripper_penalty * g, atol=1e-6)
        toggles += g.sum()
    assert toggles > 10  # random gripper commands do take effect
    qpos = np.asarray(s.pipeline_state.qpos)
    assert np.all(np.isfinite(qpos)) and np.all(np.isfinite(np.asarray(s.obs["state"])))
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    for w in range(WORLDS):
        d.qpos[:] = qpos[w]
        mujoco.mj_forward(m, d)
        assert d.ncon <= env.config.max_contacts_per_world, (w, d.ncon)


@pytest.mark.parametrize("task_id", [0, 1])
def test_success_by_hand_in_the_goal_tray_only_resting_and_released(env, task_id):
    """Ball placed by hand (qpos): at rest in the goal tray with the fingers open, success; 2 cm outside the tray,
    in the start tray, moving, or held between closed fingers, not."""
    m, task = env.mj_model, env.task
    goal = (task_id + 1) % 2
    info = {"task_id": jnp.asarray(task_id), "gripper_toggled": jnp.zeros(())}
    hooks = jax.jit(lambda d: (task.reward(d, env.tcp_pose7(d), info), task.goal_distance(d, env.tcp_pose7(d), info)))

    def at(pos, vel=(0.0, 0.0, 0.0), finger=fr3.FINGER_MAX):
        d = env.nominal_reset_data()
        d.qpos[task.ball_qpos] = [*pos, 1.0, 0.0, 0.0, 0.0]
        d.qvel[task.ball_dof[:3]] = vel
        d.qpos[task.finger_qpos] = finger
        mujoco.mj_kinematics(m, d)
        r, dist = hooks(mjx.put_data(m, d, impl="jax"))
        return float(r["success"]), float(r["gripper_penalty"]), float(dist)

    rest = env.task.rest_points[goal]
    s, pen, dist = at(rest + [0.03, -0.04, 0.0])
    assert (s, pen) == (1.0, 0.0) and dist == pytest.approx(0.05, abs=1e-5)
    assert at(rest)[2] < 1e-6
    out = orl.TRAY_INNER_HALF[0] + 0.005 + 0.02 + orl.BALL_RADIUS  # 2 cm beyond the outer wall, on the table
    on_table = [rest[0] + out, rest[1], orl.BALL_RADIUS]
    assert at(on_table)[0] == 0.0
    assert at(env.task.rest_points[task_id])[0] == 0.0  # still in the start tray
    assert at(rest, vel=(0.1, 0.0, 0.0))[0] == 0.0  # rolling
    assert at(rest, finger=orl.BALL_RADIUS - 0.004)[0] == 0.0  # squeezed between the fingers


def test_expert_relocates_both_ways_with_one_penalty_per_toggle(fns, expert_runs):
    """The registry's expert moves the ball forward (worlds 0, 2) and backward (1, 3) within 60 steps; the
    return is 1 minus the penalty for its two effective gripper commands (close, open), though it sends a
    gripper command every step."""
    rec = get_task("object_relocation")
    assert rec.expert is object_relocation_expert and rec.params == TASK and rec.task_cls is orl.ObjectRelocationTask
    first, rewards, toggles = expert_runs["first"], expert_runs["rewards"], expert_runs["toggles"]
    assert np.all((first >= 0) & (first < 60)), first
    np.testing.assert_allclose(rewards, expert_runs["successes"] - TASK.gripper_penalty * toggles, atol=1e-6)
    for w in range(WORLDS):
        g = toggles[: first[w] + 1, w]
        assert g.sum() == 2, g  # the release may be the success step itself (the ball lands at rest): 0.9
        assert rewards[: first[w] + 1, w].sum() == pytest.approx(1.0 - 2 * TASK.gripper_penalty, abs=1e-5)
    end = expert_runs["end"]
    assert np.asarray(end.metrics["goal_distance"]).max() < 0.02


def test_ball_lifted_marks_the_carry_between_the_trays(reset_state, expert_runs):
    """The progress metric evaluation records at its episode maximum: 0 with the ball resting in a tray (at
    the reset, at the success), 1 for some step of every expert episode before its success."""
    assert orl.ObjectRelocationTask.PEAK_METRICS == ("ball_lifted",)
    assert np.all(np.asarray(reset_state.metrics["ball_lifted"]) == 0.0)
    first, lifted = expert_runs["first"], expert_runs["lifted"]
    for w in range(WORLDS):
        assert lifted[: first[w], w].max() == 1.0 and lifted[first[w], w] == 0.0, lifted[:, w]
    assert set(np.unique(lifted)) <= {0.0, 1.0}


def test_reset_free_start_keeps_the_ball_and_flips_the_direction_after_success(env, fns, reset_state, expert_runs):
    end, s2 = expert_runs["end"], expert_runs["reset_free"]
    ball, dof = env.task.ball_qpos, env.task.ball_dof
    d1, d2 = end.pipeline_state, s2.pipeline_state
    np.testing.assert_array_equal(np.asarray(d2.qpos)[:, ball], np.asarray(d1.qpos)[:, ball])
    np.testing.assert_array_equal(np.asarray(d2.qvel)[:, dof], np.asarray(d1.qvel)[:, dof])
    assert np.asarray(s2.info["task_id"]).tolist() == [1, 0, 1, 0]
    tcp = np.asarray(s2.info["tcp_pose"])
    for w in range(WORLDS):
        np.testing.assert_allclose(tcp[w, :3], TASK.tray_reset_pose((w + 1) % 2)[:3], atol=2e-3)
    assert np.asarray(s2.metrics["success"]).max() == 0.0 and np.asarray(s2.info["step_count"]).max() == 0
    np.testing.assert_allclose(np.asarray(s2.info["finger_gap"]), 2 * fr3.FINGER_MAX, atol=1e-4)
    # The next episode, from there, is the other direction: the expert brings the ball back.
    assert np.all(expert_runs["first2"] >= 0), expert_runs["first2"]
    # No success, or a time-limit end: the same direction; a ball off both trays goes back into the start tray.
    keep = fns[2](jax.random.split(jax.random.PRNGKey(6), WORLDS), reset_state)
    assert np.asarray(keep.info["task_id"]).tolist() == [0, 1, 0, 1]
    timeout = end.replace(info={**end.info, "truncation": jnp.ones(WORLDS)})
    assert np.asarray(fns[2](jax.random.split(jax.random.PRNGKey(6), WORLDS), timeout).info["task_id"]).tolist() == [
        0, 1, 0, 1]
    lost_q = end.pipeline_state.qpos.at[:, ball[:3]].set(jnp.asarray([0.7, 0.0, orl.BALL_RADIUS]))
    lost = fns[2](jax.random.split(jax.random.PRNGKey(6), WORLDS), end.replace(
        pipeline_state=end.pipeline_state.replace(qpos=lost_q)))
    start = np.asarray(lost.info["task_id"])
    np.testing.assert_array_less(np.abs(np.asarray(lost.info["ball_pos"])[:, :2] - env.task.tray_centres[start, :2]),
                                 orl.RESET_NOISE + 1e-6)


def test_auto_reset_is_reset_free(env, expert_runs):
    """`step_or_reset` (what `BatchedEnv` steps with) restarts an ended world as `reset_keep_objects` does."""
    end = expert_runs["end"]
    keys = jax.random.split(jax.random.PRNGKey(4), WORLDS)
    s = jax.jit(jax.vmap(env.step_or_reset))(end, jnp.zeros((WORLDS, 7)), keys)
    want = expert_runs["reset_free"].pipeline_state.qpos
    np.testing.assert_array_equal(np.asarray(s.pipeline_state.qpos), np.asarray(want))
    assert np.asarray(s.info["task_id"]).tolist() == [1, 0, 1, 0] and np.all(np.asarray(s.info["reset_step"]) == 1)


@pytest.mark.slow
def test_scene_steps_under_warp_and_c(env, fns, reset_state):
    """Both physics paths: MJX-Warp (2 worlds, one step) and MuJoCo C (the module's env)."""
    warp = make_env(EnvConfig(task="object_relocation", cameras=()), num_worlds=2)
    assert warp.backend == "mjx-warp" and env.backend == "mujoco-c"
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    act = jnp.zeros((2, 7)).at[:, 2].set(0.5).at[:, 6].set(-1.0)
    sw = jax.jit(jax.vmap(warp.step))(jax.jit(jax.vmap(warp.reset))(keys, TRAYS[:2]), act)
    sc = fns[1](jax.tree.map(jnp.copy, reset_state), jnp.zeros((WORLDS, 7)).at[:, 2].set(0.5).at[:, 6].set(-1.0))
    for s in (sw, sc):
        assert np.all(np.isfinite(np.asarray(s.pipeline_state.qpos)))
        assert np.all(np.isfinite(np.asarray(s.obs["state"])))
    np.testing.assert_allclose(np.asarray(sw.info["tcp_pose"][:, :3]), np.asarray(sc.info["tcp_pose"][:2, :3]),
                               atol=1e-3)
    np.testing.assert_allclose(np.asarray(sw.info["ball_pos"]), np.asarray(sc.info["ball_pos"][:2]), atol=1e-3)


@pytest.mark.slow
def test_images_change_when_the_arm_moves(c_rendered):
    be = c_rendered("object_relocation")  # 32^2, impl="c" (test_env_tasks' compiled env)
    assert be.env.observation_size == {"state": (19,), "wrist_1": (32, 32, 3), "front": (32, 32, 3)}
    s = be.reset(jax.random.PRNGKey(0))
    img0 = {c: np.asarray(s.obs[c]).astype(int) for c in ("wrist_1", "front")}
    assert all(v.std() > 5 for v in img0.values())  # trays, ball, fingers: not blank
    for i in range(4):
        s = be.step(s, jnp.zeros((be.num_worlds, 7)).at[:, 2].set(1.0), jax.random.PRNGKey(i))  # EE +z: down
    for c in ("wrist_1", "front"):
        assert np.abs(np.asarray(s.obs[c]).astype(int) - img0[c]).mean() > 0.5, c


@pytest.mark.slow
def test_demos_of_both_directions(env, tmp_path):
    """One demo per direction from the module's worlds (trays alternate by world); their directions saved."""
    eps, stats = dm.collect_demos(env.config, 1, seed=0, batched=BatchedEnv(env), progress=False)
    assert len(eps) == 2 and stats["task_ids"] == [0, 1]
    for e in eps:
        assert e["actions"].shape[1] == 7 and e["dones"][-1] and e["masks"][-1] == 0.0
        assert e["rewards"].sum() == pytest.approx(1.0 - 2 * TASK.gripper_penalty, abs=1e-5)
    path = dm.save_demos(tmp_path / "reloc.npz", eps, {"task": "object_relocation", **stats})
    loaded, meta = dm.load_demos(path)
    assert meta["task_ids"] == [0, 1] and len(loaded) == 2


def test_task_config_errors_are_one_line(env):
    m_peg = assets.compile_scene("peg_insert", "peg_insert_tool")
    m = env.mj_model
    low = dataclasses.replace(TASK, target_pose=(0.485, 0.025, 0.03, *TASK.target_pose[3:]))
    cases = [
        (lambda: orl.ObjectRelocationTask(m_peg, TASK), r"the model has no 'ball'; allowed: the scene"),
        (lambda: orl.ObjectRelocationTask(m, dataclasses.replace(TASK, gripper_closed=True)),
         r"params.gripper_closed=True is invalid; allowed: False"),
        (lambda: orl.ObjectRelocationTask(m, dataclasses.replace(TASK, reset_y_offsets=(0.1,))),
         r"params.reset_y_offsets=\(0.1,\) is invalid; allowed: 2 offsets, one per tray"),
        (lambda: orl.ObjectRelocationTask(m, serl.get_task_params("object_relocation", "fractalserl")),
         r"the reset pose of task_id 0 at xy=\(0.55, 0.025\) is not above tray 0"),
        (lambda: orl.ObjectRelocationTask(m, low),
         r"the lowest TCP z=0.0290 \(target \+ box low\) is invalid; allowed: 0.044 < z < 0.062"),
        (lambda: Env(EnvConfig(task="object_relocation", cameras=("wrist_2",)), orl.ObjectRelocationTask),
         r"camera 'wrist_2' is invalid for object_relocation; allowed: front, wrist_1"),
    ]
    for fn, match in cases:
        with pytest.raises(ValueError, match=match) as e:
            fn()
        assert "\n" not in str(e.value)
