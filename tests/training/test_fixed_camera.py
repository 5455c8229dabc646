"""The fixed (exocentric) camera in training: its M from the simulated camera (exact) or from rendered markers
(calibrated), the run's layout, one jitted train call, and the sampled images of copy k against a direct warp."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.buffer import replay
from symmgrid_mjx.envs import EnvConfig
from symmgrid_mjx.envs import cameras as env_cameras
from symmgrid_mjx.symmetry import (
    GridParams,
    copy_translation,
    inverse_shift_homographies,
    project,
    relative_to_base,
    warp_images,
)
from symmgrid_mjx.training import programs
from symmgrid_mjx.training.config import (
    TrainConfig,
    calibrate_fixed_camera,
    fixed_camera_homography,
    resolve_profile,
)

RES = 32
FRONT = {"env.task": "peg_insert", "env.cameras": ("wrist_1", "front"), "env.image_size": RES, "env.impl": "c",
         "run.num_worlds": 2, "run.batch_size": 8, "run.updates_per_iter": 4, "run.iters_per_call": 1,
         "run.online_capacity": 64, "run.demo_capacity": 16, "run.eval_episodes": 2, "run.num_demos": 1,
         "symmetry.K": 3, "symmetry.width": 0.3,
         "agent.network.hidden_dims": (64, 64), "agent.network.conv_features": (16, 16, 16, 16)}  # smaller: cheaper
# Table points between the front camera and the robot and peg board (no marker hidden), >= 5 px inside at 64^2.
VISIBLE = np.array([[x, y] for x in (0.68, 0.75) for y in (-0.15, -0.05, 0.05, 0.15)])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One compiled front-camera trainer after two `train` calls (the online buffer holds 4 transitions)."""
    cfg = resolve_profile({**FRONT, "run.run_dir": str(tmp_path_factory.mktemp("front"))}, "cpu")
    trainer = programs.Trainer(programs.make_setup(cfg))
    ts = trainer.initial_state()
    img = lambda v: jnp.full((1, RES, RES, 3), v, jnp.uint8)  # noqa: E731
    obs = {"state": jnp.zeros((1, 19)), "wrist_1": img(10), "front": img(20)}
    demo = {"observations": obs, "actions": jnp.zeros((1, 6)), "rewards": jnp.ones(1), "masks": jnp.zeros(1),
            "dones": jnp.ones(1, bool), "next_observations": obs,
            "reset_pose": jnp.array([[0.5, 0, 0.2, 1, 0, 0, 0.0]])}
    ts = ts.replace(demo=jax.vmap(lambda d: replay.insert(trainer.setup.demo_spec, d, demo))(ts.demo))
    ts, info = trainer.train(ts)
    ts, _ = trainer.train(ts)  # donates the first call's state
    jax.block_until_ready(ts.env_steps)
    return trainer, ts, info


def test_front_camera_config_layout_and_train_call(trained):
    trainer, ts, info = trained
    cfg = trainer.setup.cfg
    m = fixed_camera_homography("peg_insert", "front", RES)
    assert [c for c, _ in cfg.symmetry.exo_homographies] == ["front"]
    assert np.allclose(np.reshape(cfg.symmetry.exo_homographies[0][1], (3, 3)), m)
    layout = trainer.setup.online_spec.layout
    assert layout.ego_keys == ("wrist_1",) and layout.exo_keys == ("front",)
    assert np.allclose(layout.homography("front"), m)
    assert cfg.agent.network.image_keys == ("wrist_1", "front")  # the policy sees the unwarped front image
    assert int(ts.env_steps[0]) == 4 and int(ts.updates[0]) == 8
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(info))
    assert trainer.trace_counts["train"] == 1  # no retrace on the second call
    # M goes to the run directory's config.json (runner writes to_dict()) and comes back on load.
    d = json.loads(json.dumps(cfg.to_dict()))
    assert np.allclose(np.reshape(d["symmetry"]["exo_homographies"][0][1], (3, 3)), m)
    assert TrainConfig.from_dict(d).symmetry == cfg.symmetry


def _stored_reset_pose(online: replay.ReplayState, state: np.ndarray) -> np.ndarray:
    """Reset pose of the stored transition whose state is `state` (host search of the buffer)."""
    st, rp = np.asarray(online.state), np.asarray(online.reset_pose)  # (N, L, ...)
    hit = np.argwhere(np.all(st == state, -1))
    assert len(hit), "sampled state not found in the buffer"
    return rp[tuple(hit[0])]


def test_sampled_front_image_is_the_stored_frame_warped_with_copy_k(trained):
    trainer, ts, _ = trained
    spec = trainer.setup.online_spec
    online = jax.tree.map(lambda x: x[0], ts.online)
    key, n = jax.random.PRNGKey(3), 32
    grid = GridParams(jnp.int32(3), jnp.float32(0.3))
    # The same key draws the same real transitions whatever the grid: K = 1 gives them untranslated, unwarped.
    plain = replay.sample(spec, online, key, n, grid=GridParams(jnp.int32(1), jnp.float32(0.3)))
    copies = replay.sample(spec, online, key, n, grid=grid)
    k = np.asarray(copies["copy_index"])
    assert {4} < set(k.tolist())  # the identity copy (centre of K = 3) and shifted ones
    m = trainer.setup.online_spec.layout.homography("front")
    state = np.asarray(plain["observations"]["state"])
    reset = np.stack([_stored_reset_pose(online, s) for s in state])
    d_base = relative_to_base(jnp.concatenate([copy_translation(grid, jnp.asarray(k)), jnp.zeros((n, 1))], -1),
                              jnp.asarray(reset))  # frame "relative": the world-plane displacement of copy k
    hinv = inverse_shift_homographies(m, d_base[:, :2])
    moved = 0
    for part in ("observations", "next_observations"):
        stored, got = plain[part]["front"], np.asarray(copies[part]["front"]).astype(int)
        want = np.asarray(warp_images(stored, hinv)).astype(int)
        assert np.abs(got - want).max() <= 1 and np.mean(got != want) < 0.01
        assert np.array_equal(got[k == 4], np.asarray(stored)[k == 4])  # identity copy: bit-exact
        assert np.array_equal(np.asarray(copies[part]["wrist_1"]), np.asarray(plain[part]["wrist_1"]))  # ego
        moved += int(np.sum(np.any(got[k != 4] != np.asarray(stored)[k != 4], axis=(1, 2, 3))))
    assert moved > 0  # the shifted copies' images do change


def test_exact_m_projects_plane_points_where_the_camera_renders_them():
    for res, radius_scale in ((64, 2.5), (256, 1.0)):
        m = fixed_camera_homography("peg_insert", "front", res)
        pix = env_cameras.render_marker_centroids("peg_insert", "front", VISIBLE, res,
                                                  radius=radius_scale * env_cameras.MARKER_RADIUS_M)
        assert np.all(np.isfinite(pix))
        err = np.linalg.norm(project(m, VISIBLE) - pix, axis=1)
        assert err.max() < (1.0 if res == 64 else 0.5), (res, err)
        # The geometry's own pinhole projection agrees with M on the plane.
        geo = env_cameras.fixed_camera_geometry("peg_insert", "front", res)
        assert np.allclose(geo.project(np.c_[VISIBLE, np.zeros(len(VISIBLE))]), project(m, VISIBLE), atol=1e-6)


def test_calibrated_m_is_close_to_the_exact_one():
    cal = calibrate_fixed_camera("peg_insert", "front", 64)
    assert cal.num_inliers >= 10 and cal.rmse < 0.5  # at the 256^2 calibration render
    exact = fixed_camera_homography("peg_insert", "front", 64)
    xy = np.stack(np.meshgrid(np.linspace(0.45, 0.8, 8), np.linspace(-0.25, 0.3, 8), indexing="ij"), -1).reshape(-1, 2)
    assert np.linalg.norm(project(cal.M, xy) - project(exact, xy), axis=1).max() < 0.5  # px at 64^2
    cfg = TrainConfig().with_overrides({"env.cameras": ("front",), "env.image_size": 64,
                                        "symmetry.homography": "calibrated"})
    assert np.allclose(np.reshape(cfg.symmetry.exo_homographies[0][1], (3, 3)), cal.M)


def test_camera_errors_are_one_line():
    import mujoco

    sky = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom name="table" type="plane" size="1 1 0.1"/>'
        '<camera name="front" pos="1 0 0.5" xyaxes="0 1 0 1 0 0"/></worldbody></mujoco>')  # looks up
    cases = [
        (lambda: EnvConfig(cameras=("wrist_1", "top")), r"camera 'top' is invalid; allowed: wrist_1, wrist_2, front"),
        (lambda: fixed_camera_homography("peg_insert", "top", 32), r"camera 'top' is invalid; allowed: front, wrist_1"),
        (lambda: fixed_camera_homography("peg_insert", "wrist_1", 32),
         r"camera 'wrist_1' moves with body .* no fixed plane homography"),
        (lambda: env_cameras.fixed_camera_geometry("peg_insert", "front", 32, m=sky),
         r"camera 'front' .* does not look down at the plane z=0.000 m"),
        (lambda: TrainConfig().with_overrides({"symmetry.homography": "both"}),
         r"homography='both' is invalid; allowed: exact, calibrated"),
    ]
    for fn, msg in cases:
        with pytest.raises(ValueError, match=msg) as e:
            fn()
        assert "\n" not in str(e.value)
