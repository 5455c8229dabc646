"""Hidden-geom culling: the support functions, the conservative reach test, the peg env's culled set,
bit-exact images, and the fallback to every geom when the guard fails."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from symmgrid_mjx.envs import culling

G = mujoco.mjtGeom
TYPES = (G.mjGEOM_SPHERE, G.mjGEOM_CAPSULE, G.mjGEOM_CYLINDER, G.mjGEOM_BOX, G.mjGEOM_ELLIPSOID)


def _surface_points(t: int, s: np.ndarray, rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Points on (or, for the box, the corners of) a geom's surface, in its own frame."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if t == G.mjGEOM_SPHERE:
        return s[0] * u
    if t == G.mjGEOM_CAPSULE:
        z = np.where(rng.uniform(size=n) < 0.5, rng.choice([-s[1], s[1]], n), rng.uniform(-s[1], s[1], n))
        return s[0] * u + np.c_[np.zeros((n, 2)), z]  # half the points on the end caps' spheres
    if t == G.mjGEOM_CYLINDER:
        ang = rng.uniform(0, 2 * np.pi, n)
        return np.c_[s[0] * np.cos(ang), s[0] * np.sin(ang), rng.choice([-s[1], s[1]], n)]
    if t == G.mjGEOM_BOX:
        return np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]) * s
    return s * u  # ellipsoid


def test_geom_min_along_is_exact_for_each_type():
    rng = np.random.default_rng(0)
    for t in TYPES:
        for _ in range(10):
            s = rng.uniform(0.01, 0.2, 3)
            rot = R.random(random_state=rng).as_matrix()
            pos = rng.normal(size=3)
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            got = float(culling.geom_min_along(np.array([t]), jnp.asarray(s[None]), jnp.asarray(pos[None]),
                                               jnp.asarray(rot[None]), jnp.asarray(n[None]))[0])
            pts = pos + _surface_points(t, s, rng) @ rot.T
            sampled = float((pts @ n).min())
            assert got <= sampled + 1e-5, (t, got, sampled)  # never above the true minimum (sound)
            assert sampled - got < 0.02 * s.max() + 1e-5, (t, got, sampled)  # and tight


def _camera_model(fovy: float) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody><body name="b"><camera name="c" fovy="{fovy}" xyaxes="0 1 0 -1 0 0.3"/>'
        "</body></worldbody></mujoco>")


def test_reach_test_is_conservative_against_sampled_frustum_points():
    """A geom `hidden` passes has no point inside the camera's (unwidened) pyramid of rays; and the test
    passes geoms outside it, not only ones far behind."""
    rng = np.random.default_rng(1)
    n_hidden = n_visible = 0
    for fovy in (30.0, 58.0, 90.0):
        m = _camera_model(fovy)
        normals = culling.separating_normals(m, 0)
        t = np.tan(np.deg2rad(fovy / 2))
        for _ in range(150):
            gt = TYPES[rng.integers(len(TYPES))]
            s = rng.uniform(0.02, 0.15, 3)
            rot = R.random(random_state=rng).as_matrix()
            pos = rng.uniform(-0.6, 0.6, 3)
            cam_rot = R.random(random_state=rng).as_matrix()
            cam_pos = rng.uniform(-0.1, 0.1, 3)
            ok = bool(culling.hidden(np.array([gt]), jnp.asarray(s[None]), jnp.asarray(normals[None]),
                                     jnp.asarray(pos[None]), jnp.asarray(rot[None]),
                                     jnp.asarray(cam_pos[None]), jnp.asarray(cam_rot[None])))
            if gt == G.mjGEOM_BOX:
                local_pts = rng.uniform(-1, 1, (3000, 3)) * s
            else:  # the geom is convex and holds its centre: scaled surface points lie inside it
                local_pts = _surface_points(gt, s, rng, 3000) * rng.uniform(0, 1, (3000, 1))
            inside_geom = pos + local_pts @ rot.T
            local = (inside_geom - cam_pos) @ cam_rot  # camera frame: rays (u, v, -1) s, s >= 0
            depth = -local[:, 2]
            in_view = (depth > 0) & (np.abs(local[:, 0]) <= t * depth) & (np.abs(local[:, 1]) <= t * depth)
            if ok:
                n_hidden += 1
                assert not in_view.any(), (fovy, gt, pos)
            elif in_view.any():
                n_visible += 1
    assert n_hidden > 50 and n_visible > 50, (n_hidden, n_visible)


def test_non_pinhole_cameras_cull_nothing():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body name="b"><camera name="c" projection="orthographic" fovy="0.5"/>'
        '<body name="k"><geom size="0.1"/><camera name="d"/></body></body></worldbody></mujoco>')
    assert culling.separating_normals(m, 0) is None
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert culling.cull_candidates(m, d, [0, 1]).size == 0


def test_peg_env_culls_exactly_the_arm_links(peg_env):
    m = peg_env.mj_model
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) for g in peg_env.culled_geoms}
    links = {f"fr3_link{i}" for i in range(1, 8)}
    assert names == links
    assert len(peg_env.culled_geoms) == sum(
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) in links for b in m.geom_bodyid)


@pytest.mark.slow
def test_culled_render_is_bit_exact_and_falls_back_when_a_link_is_in_view(peg_env, peg_batched, peg_reset_state):
    assert np.all(np.asarray(peg_reset_state.metrics["render_culled"]) == 1.0)
    cams = peg_env.renderer
    render = {name: jax.jit(lambda d, f=f: f(d)[1]) for name, f in (
        ("env", peg_env.render_batch), ("full", cams.render_all_geoms), ("culled", cams.render_culled))}
    s = peg_reset_state
    a = jax.random.uniform(jax.random.PRNGKey(3), (s.reward.shape[0], 6), minval=-1, maxval=1)
    s = peg_batched.step(jax.tree.map(jnp.copy, s), a, jax.random.PRNGKey(4))
    d = s.pipeline_state
    assert bool(cams.culling_holds(d))
    got, ref, culled = render["env"](d), render["full"](d), render["culled"](d)
    for cam in peg_env.cameras:
        np.testing.assert_array_equal(np.asarray(got[cam]), np.asarray(ref[cam]))
        np.testing.assert_array_equal(np.asarray(culled[cam]), np.asarray(ref[cam]))
    # Turn the cameras round to face the arm: the guard fails and the env renders every geom.
    flip = jnp.asarray(R.from_euler("x", 180, degrees=True).as_matrix(), jnp.float32)
    d_up = d.replace(cam_xmat=d.cam_xmat @ flip)
    assert not bool(cams.culling_holds(d_up))
    got, ref, culled = render["env"](d_up), render["full"](d_up), render["culled"](d_up)
    differs = False
    for cam in peg_env.cameras:
        np.testing.assert_array_equal(np.asarray(got[cam]), np.asarray(ref[cam]))
        differs |= bool(np.any(np.asarray(culled[cam]) != np.asarray(ref[cam])))
    assert differs  # the links are in view: the culled BVH alone would have dropped them


def test_camera_normals_pad_cameras_with_different_counts():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body name="b"><camera name="c" fovy="58"/>'  # looks down -z: one body axis
        '<camera name="e" fovy="30" xyaxes="1 -1 0 1 1 -2"/></body></worldbody></mujoco>')  # along -(1,1,1): three
    each = [culling.separating_normals(m, c) for c in (0, 1)]
    assert len(each[0]) != len(each[1])  # the case the padding is for
    both = culling.camera_normals(m, [0, 1])
    assert both.shape == (2, max(map(len, each)), 3)
    for n, got in zip(each, both, strict=True):
        np.testing.assert_array_equal(got[: len(n)], n)
        assert {tuple(v) for v in got} == {tuple(v) for v in n}  # padding only repeats a normal
