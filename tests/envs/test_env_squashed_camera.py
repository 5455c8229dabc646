"""The relocation's squashed front camera: SERL resizes its whole 640x480 frame to the square (no crop), so the
sim's square render is that frame squashed (fovy kept, fx / fy = 3/4), its exact M agrees with the rendered
marker centroids and with SERL's uncropped `learning_homography` of the true 4:3 camera; the scenes squash
exactly the cameras SERL leaves uncropped."""

import math

import mujoco
import numpy as np
import pytest

from symmgrid_mjx.envs import assets, registry
from symmgrid_mjx.envs import cameras as env_cameras
from symmgrid_mjx.robot import serl
from symmgrid_mjx.symmetry import camera_plane_homography, learning_homography, project

TASK = "object_relocation"
RES = 64
TAN_Y = math.tan(math.radians(45.0) / 2.0)  # scene_common.xml's front fovy
# Tray-floor points (z = FLOOR_Z) clear of the walls and of the ball resting in tray 0, >= 5 px inside.
FLOOR_POINTS = np.array([[x, y] for x in (0.43, 0.49) for y in (-0.11, -0.05, 0.095, 0.165)])


def _m(k: np.ndarray, geo: env_cameras.CameraGeometry) -> np.ndarray:
    return camera_plane_homography(k, *geo.opencv_pose(), geo.plane_z)


def test_front_is_squashed_at_a_square_render_and_the_true_camera_at_640x480():
    m = env_cameras.compile_task_scene(TASK)
    cam = m.camera("front").id
    assert assets.squashed_cameras(m) == ("front",)
    assert m.cam_fovy[cam] == pytest.approx(45.0, abs=1e-5)  # the vertical field unchanged
    geo = env_cameras.fixed_camera_geometry(TASK, "front", RES, m)
    k = geo.intrinsics
    np.testing.assert_allclose(k, [[0.5 * RES / (4 / 3 * TAN_Y), 0, 31.5], [0, 0.5 * RES / TAN_Y, 31.5], [0, 0, 1]],
                               rtol=1e-6)
    assert k[0, 0] / k[1, 1] == pytest.approx(0.75, rel=1e-6)  # fx / fy at the square render
    # The true camera: its whole field at 640x480 has square pixels, 4/3 the horizontal tangent.
    k_full = env_cameras.render_intrinsics(env_cameras.stretch_sensor(m, cam, 640, 480), cam, 640, 480)
    np.testing.assert_allclose(k_full, [[240 / TAN_Y, 0, 319.5], [0, 240 / TAN_Y, 239.5], [0, 0, 1]], rtol=1e-6)
    # SERL's uncropped resize of that frame is the sim's square M; its centred crop is not.
    m_full, m_sim = _m(k_full, geo), _m(k, geo)
    sq = learning_homography(m_full, (640, 480), RES, cropped=False)
    assert np.allclose(sq / sq[2, 2], m_sim / m_sim[2, 2], rtol=1e-6, atol=1e-9)
    cr = learning_homography(m_full, (640, 480), RES, cropped=True)
    assert np.abs(project(cr, FLOOR_POINTS) - project(m_sim, FLOOR_POINTS)).max() > 3.0
    # The stretch keeps the field: at the square it is the model itself.
    assert np.allclose(env_cameras.render_intrinsics(env_cameras.stretch_sensor(m, cam, RES, RES), cam, RES, RES), k)


def test_scenes_squash_exactly_the_cameras_serl_leaves_uncropped():
    for name in registry.available_tasks():
        m = env_cameras.compile_task_scene(name)
        params = registry.get_task(name).params
        assert set(assets.squashed_cameras(m)) == set(params.uncropped_cameras), name
        for c in set(params.cameras) - set(params.uncropped_cameras):  # cropped ones: square pixels
            k = env_cameras.render_intrinsics(m, m.camera(c).id, RES, RES)
            assert k[0, 0] == pytest.approx(k[1, 1], rel=1e-6), (name, c)
    assert serl.OBJECT_RELOCATION.uncropped_cameras == ("front",)


def test_exact_squashed_m_projects_floor_points_where_the_camera_renders_them():
    geo = env_cameras.fixed_camera_geometry(TASK, "front", RES)
    pix = env_cameras.render_marker_centroids(TASK, "front", FLOOR_POINTS, RES,
                                              radius=2.5 * env_cameras.MARKER_RADIUS_M)
    assert np.all(np.isfinite(pix)) and np.all((pix > 5) & (pix < RES - 5)), pix
    m_sim = _m(geo.intrinsics, geo)
    err = np.linalg.norm(project(m_sim, FLOOR_POINTS) - pix, axis=1)
    assert err.max() < 0.5, err
    xyz = np.c_[FLOOR_POINTS, np.full(len(FLOOR_POINTS), geo.plane_z)]
    assert np.allclose(geo.project(xyz), project(m_sim, FLOOR_POINTS), atol=1e-6)
    # A square-pixel (fovy) camera's M, as before the squash, is pixels off the render.
    k_fovy = geo.intrinsics.copy()
    k_fovy[0, 0] = k_fovy[1, 1]
    assert np.linalg.norm(project(_m(k_fovy, geo), FLOOR_POINTS) - pix, axis=1).max() > 2.0


def test_squash_and_stretch_errors_are_one_line():
    def spec(extra: str, camera: str = 'fovy="45"') -> mujoco.MjSpec:
        return mujoco.MjSpec.from_string(f'<mujoco><custom>{extra}</custom><worldbody><camera name="front" {camera}/>'
                                         '</worldbody></mujoco>')

    cam_ok = '<text name="squash_cameras" data="front"/>'
    aspect = '<numeric name="squash_aspect" data="{}"/>'
    fovy_model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><camera name="c" fovy="45"/></worldbody></mujoco>')
    cases = [
        (lambda: assets._squash_cameras(spec(cam_ok)), r"squash_aspect=nan is invalid; allowed: a frame width"),
        (lambda: assets._squash_cameras(spec(cam_ok + aspect.format(0))), r"squash_aspect=0.0 is invalid"),
        (lambda: assets._squash_cameras(spec('<text name="squash_cameras" data="top"/>' + aspect.format(1.5))),
         r"squash_cameras camera 'top' is invalid; allowed: front"),
        (lambda: assets._squash_cameras(spec(cam_ok + aspect.format(1.5), 'sensorsize="4 3" focal="3 3"')),
         r"camera 'front' is invalid; allowed: a perspective fovy camera"),
        (lambda: env_cameras.stretch_sensor(fovy_model, 0, 64, 48), r"camera 'c' has no sensorsize; allowed"),
        (lambda: env_cameras.stretch_sensor(fovy_model, 0, 0, 48), r"resolution 0x48 is invalid"),
    ]
    for fn, msg in cases:
        with pytest.raises(ValueError, match=msg) as e:
            fn()
        assert "\n" not in str(e.value)
    # A valid declaration: fovy kept, focal x = focal y / aspect on a unit square sensor.
    s = spec(cam_ok + aspect.format(2.0))
    assets._squash_cameras(s)
    m = s.compile()
    assert m.cam_fovy[0] == pytest.approx(45.0, abs=1e-5)
    assert m.cam_intrinsic[0, 0] == pytest.approx(m.cam_intrinsic[0, 1] / 2.0, rel=1e-6)
