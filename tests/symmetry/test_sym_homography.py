"""Homography: camera model, MuJoCo conventions, calibration, rescaling, and the JAX warp vs OpenCV.

Tolerance vs OpenCV: cv2.warpPerspective/cv2.remap with INTER_LINEAR quantise source coordinates to
1/32 px (INTER_TAB_SIZE) and, for uint8, use fixed-point interpolation weights; our warp is exact float
bilinear. So results may differ by a grey level or two; we allow <= 2 and require exactness at H = I.
"""

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from symmgrid_mjx.symmetry import (
    calibrate_homography,
    camera_plane_homography,
    crop_homography,
    intrinsics_from_fovy,
    inverse_shift_homographies,
    mujoco_camera_to_opencv,
    precompute_inverse_homographies,
    project,
    rescale_homography,
    shift_homography,
    warp_images,
)

PAPER_M128 = np.array([[-66.3742, 99.7526, 62.9547], [5.5959, 4.3313, 21.4402], [-1.0581, 0.0157, 1]])


def _look_at(cam_pos, target):
    """World->camera (OpenCV) rotation for a camera at cam_pos looking at target, image-down ~ -z."""
    z = np.asarray(target, float) - cam_pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r_wc = np.stack([x, y, z])
    return r_wc, -r_wc @ cam_pos


def _front_camera(w=640, h=480):
    k = intrinsics_from_fovy(58.0, w, h)
    r_wc, t_wc = _look_at(np.array([1.1, 0.05, 0.55]), np.array([0.5, 0.0, 0.0]))
    return k, r_wc, t_wc


def test_intrinsics_from_fovy():
    k = intrinsics_from_fovy(90.0, 128, 64)
    np.testing.assert_allclose(k, [[32.0, 0, 63.5], [0, 32.0, 31.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="fovy_deg=0"):
        intrinsics_from_fovy(0, 128, 128)


def test_camera_plane_homography_matches_projectpoints():
    k, r_wc, t_wc = _front_camera()
    z = 0.02
    m = camera_plane_homography(k, r_wc, t_wc, z)
    xy = np.random.default_rng(0).uniform([0.3, -0.25], [0.7, 0.25], (50, 2))
    pts = np.concatenate([xy, np.full((50, 1), z)], 1)
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(r_wc)[0], t_wc, k, None)
    np.testing.assert_allclose(project(m, xy), ref[:, 0], atol=1e-6)
    assert m[2, 2] == 1.0


def test_mujoco_camera_convention_with_mjdata():
    xml = """<mujoco><worldbody>
      <camera name="front" pos="1.1 0.05 0.55" xyaxes="0 1 0 -0.6 0 0.8" fovy="58"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pos, xmat = data.cam_xpos[0], data.cam_xmat[0]
    r_wc, t_wc = mujoco_camera_to_opencv(pos, xmat)
    np.testing.assert_allclose(r_wc @ r_wc.T, np.eye(3), atol=1e-9)
    k = intrinsics_from_fovy(float(model.cam_fovy[0]), 128, 96)
    axes = xmat.reshape(3, 3)  # columns: MuJoCo camera x (right), y (up), z (backwards) in world

    def pix(p):
        q = k @ (r_wc @ p + t_wc)
        assert q[2] > 0  # in front of the camera
        return q[:2] / q[2]

    ahead = pos - 1.0 * axes[:, 2]  # MuJoCo cameras look down -z
    np.testing.assert_allclose(pix(ahead), [63.5, 47.5], atol=1e-9)
    assert pix(ahead + 0.1 * axes[:, 0])[0] > 63.5  # camera-right is image-right (+u)
    assert pix(ahead + 0.1 * axes[:, 1])[1] < 47.5  # camera-up is image-up (-v)
    # vertical half-fov: a point at the top edge angle lands at the top pixel edge (v = -0.5)
    top = pos + np.tan(np.radians(29.0)) * axes[:, 1] - axes[:, 2]
    assert pix(top)[1] == pytest.approx(-0.5, abs=1e-9)


def test_rescale_pixel_centre_rule_and_crop():
    k, r_wc, t_wc = _front_camera()
    m = camera_plane_homography(k, r_wc, t_wc, 0.0)
    m_small = rescale_homography(m, (640, 480), (128, 96))
    xy = np.random.default_rng(1).uniform([0.3, -0.2], [0.7, 0.2], (20, 2))
    q = project(m, xy)
    np.testing.assert_allclose(project(m_small, xy), 0.2 * (q + 0.5) - 0.5, atol=1e-9)
    # rescaling == the camera rendered at the small resolution directly (same fovy)
    m_direct = camera_plane_homography(intrinsics_from_fovy(58.0, 128, 96), r_wc, t_wc, 0.0)
    np.testing.assert_allclose(project(m_small, xy), project(m_direct, xy), atol=1e-9)
    m_crop = crop_homography(m, 80, 0)
    np.testing.assert_allclose(project(m_crop, xy), q - [80, 0], atol=1e-9)


def test_calibration_recovers_m_with_noise_and_20pct_outliers():
    rng = np.random.default_rng(3)
    k, r_wc, t_wc = _front_camera()
    m = camera_plane_homography(k, r_wc, t_wc, 0.01)
    n, n_out = 50, 10
    xy = rng.uniform([0.3, -0.25], [0.7, 0.25], (n, 2))
    px = project(m, xy) + rng.normal(0, 0.5, (n, 2))
    out = rng.choice(n, n_out, replace=False)
    px[out] += rng.uniform(25, 80, (n_out, 2)) * rng.choice([-1, 1], (n_out, 2))
    cal = calibrate_homography(xy, px, ransac_threshold=3.0)
    assert not cal.inliers[out].any()  # every outlier rejected
    assert cal.num_inliers >= n - n_out - 2
    assert cal.rmse < 1.0 and cal.max_error < 3.0
    grid = np.stack(np.meshgrid(np.linspace(0.3, 0.7, 9), np.linspace(-0.25, 0.25, 9)), -1).reshape(-1, 2)
    err = np.linalg.norm(project(cal.M, grid) - project(m, grid), axis=1)
    assert err.max() < 1.5 and err.mean() < 0.5  # noise is 0.5 px per axis; corners extrapolate most
    np.testing.assert_allclose(cal.M / cal.M[2, 2], m, rtol=0.05, atol=0.05 * np.abs(m).max())
    with pytest.raises(ValueError, match="too few"):
        calibrate_homography(xy[:3], px[:3])


def test_shift_homography_moves_plane_points_and_inverse_forms_agree():
    m = PAPER_M128
    rng = np.random.default_rng(4)
    p, d = rng.uniform(-0.1, 0.1, (5, 2)), rng.uniform(-0.1, 0.1, (5, 2))
    for pi, di in zip(p, d, strict=True):
        h = shift_homography(m, di)
        np.testing.assert_allclose(project(h, project(m, pi[None])), project(m, (pi + di)[None]), atol=1e-6)
    hinv_jax = np.asarray(inverse_shift_homographies(m, jnp.asarray(d, jnp.float32)))
    hinv_tab = precompute_inverse_homographies(m, d)
    hinv_ref = np.stack([np.linalg.inv(shift_homography(m, di)) for di in d])
    np.testing.assert_allclose(hinv_tab, hinv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(hinv_jax, hinv_ref, rtol=1e-4, atol=1e-4)
    assert np.array_equal(np.asarray(inverse_shift_homographies(m, jnp.zeros(2))), np.eye(3))


def _smooth(rng, h, w):
    return cv2.resize(rng.integers(0, 256, (5, 7, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)


def _random_h(rng, w, h):
    if rng.random() < 0.5:  # a generic perspective map
        return np.eye(3) + rng.normal(0, [[0.05, 0.05, 0.05 * w], [0.05, 0.05, 0.05 * h], [5e-4, 5e-4, 0]])
    m = rescale_homography(PAPER_M128, (128, 128), (w, h))  # a SymmGrid shift
    return np.linalg.inv(shift_homography(m, rng.uniform(-0.15, 0.15, 2)))


def test_warp_matches_cv2_warpperspective_and_remap_within_2_levels():
    rng = np.random.default_rng(5)
    h, w = 48, 64
    imgs, hs = [], []
    for i in range(24):
        imgs.append(_smooth(rng, h, w) if i % 2 else rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        hs.append(_random_h(rng, w, h))
    hs32 = jnp.asarray(np.stack(hs), jnp.float32)
    ours = np.asarray(jax.jit(warp_images)(jnp.asarray(np.stack(imgs)), hs32))
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    worst = 0
    for img, hm, o in zip(imgs, hs, ours, strict=True):
        ref = cv2.warpPerspective(img, hm, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
        s = hm @ np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)])
        mx, my = (s[:2] / s[2]).reshape(2, h, w).astype(np.float32)
        ref2 = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        for r in (ref, ref2):
            diff = np.abs(o.astype(int) - r)
            worst = max(worst, diff.max())
            assert diff.mean() < 0.6
    assert worst <= 2


def test_warp_exact_at_identity_and_replicates_edges():
    rng = np.random.default_rng(6)
    img = rng.integers(0, 256, (3, 20, 30, 3), dtype=np.uint8)
    out = np.asarray(warp_images(jnp.asarray(img), jnp.broadcast_to(jnp.eye(3), (3, 3, 3))))
    assert np.array_equal(out, img)
    # a pure shift by 100 px to the left in the source: everything replicates the right edge column
    shift = np.array([[1.0, 0, 100], [0, 1, 0], [0, 0, 1]], np.float32)
    out = np.asarray(warp_images(jnp.asarray(img[0]), jnp.asarray(shift)))
    assert np.array_equal(out, np.broadcast_to(img[0][:, -1:], out.shape))
    # integer shift is exact; float images keep their dtype
    shift = np.array([[1.0, 0, 2], [0, 1, -1], [0, 0, 1]], np.float32)
    out = np.asarray(warp_images(jnp.asarray(img[0]), jnp.asarray(shift)))
    assert np.array_equal(out[1:, :-2], img[0][:-1, 2:])
    assert warp_images(jnp.asarray(img[0], jnp.float32), jnp.eye(3)).dtype == jnp.float32


def test_warp_moves_a_plane_dot_to_its_translated_pixel():
    """Sign check: a dot at plane point p appears, after the warp for D, at M (p + D)."""
    m = PAPER_M128
    img = np.zeros((128, 128, 3), np.uint8)
    p, d = np.array([0.05, 0.0]), np.array([0.03, -0.04])
    u, v = np.round(project(m, p[None])[0]).astype(int)
    img[v - 1:v + 2, u - 1:u + 2] = 255
    out = np.asarray(warp_images(jnp.asarray(img), inverse_shift_homographies(m, jnp.asarray(d))))
    ys, xs = np.nonzero(out[..., 0] > 60)
    target = project(m, (p + d)[None])[0] + (np.array([u, v]) - project(m, p[None])[0])
    assert np.hypot(xs.mean() - target[0], ys.mean() - target[1]) < 1.0


def test_warp_vmap_and_jit_agree():
    rng = np.random.default_rng(7)
    img = jnp.asarray(rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8))
    hs = jnp.asarray(np.stack([_random_h(rng, 16, 16) for _ in range(4)]), jnp.float32)
    a = warp_images(img, hs)
    b = jax.jit(warp_images)(img, hs)
    c = jax.vmap(warp_images)(img, hs)
    assert np.abs(np.asarray(a, int) - np.asarray(b, int)).max() <= 1
    assert np.abs(np.asarray(a, int) - np.asarray(c, int)).max() <= 1
