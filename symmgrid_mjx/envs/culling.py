"""Hidden-geom culling for the cameras: geoms no ray of any active camera can hit leave the render's BVH.

Owns the geometry: which geoms a camera's pyramid of rays cannot reach (`separating_normals`,
`camera_normals`, `cull_candidates`) and the per-world guard (`hidden`, pure and jittable) that proves it again at every
render. A ray of a perspective camera at `o` with direction `d` reaches only points `o + s d`, s >= 0.
For each outward normal `n` with `n . d <= 0` for every ray of the camera (its four side planes, the
plane through the camera facing away from the view, and any axis of the camera's body that points away
from every ray), a geom whose every point `x` has `(x - o) . n >= margin` is out of reach. The test is
conservative: a geom it passes is never in the image, so dropping it from the BVH leaves every pixel as
it was (shadows are off, so an unseen geom shades nothing).

The env culls only geoms on the cameras' own kinematic chain (strict ancestors of the camera bodies, e.g.
the FR3's links for the wrist cameras) that pass the test at the reset pose. At every render, `hidden`
re-checks them per world; if any world fails, that step renders with the full BVH instead (`Env`).
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

CULL_MARGIN_M = 1e-3  # a culled geom must be this far outside a separating plane
CULL_MARGIN_DEG = 2.0  # the camera's half field of view is widened by this much
_CULLABLE = {
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
}


def separating_normals(m: mujoco.MjModel, cam: int, aspect: float = 1.0) -> np.ndarray | None:
    """(k, 3) outward normals, in the camera's frame, of half-spaces through the camera that hold every ray
    of camera `cam` (image width / height = `aspect`); None for a camera whose rays are not a fovy pinhole
    (orthographic, or intrinsics from a sensor size)."""
    if int(m.cam_projection[cam]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE) or m.cam_sensorsize[cam, 1] != 0:
        return None
    ty = np.tan(np.deg2rad(0.5 * float(m.cam_fovy[cam]) + CULL_MARGIN_DEG))
    tx = np.tan(np.arctan(aspect * np.tan(np.deg2rad(0.5 * float(m.cam_fovy[cam])))) + np.deg2rad(CULL_MARGIN_DEG))
    # Camera frame: x right, y up, rays (u, v, -1) with |u| <= tx, |v| <= ty.
    normals = [(1.0, 0.0, tx), (-1.0, 0.0, tx), (0.0, 1.0, ty), (0.0, -1.0, ty), (0.0, 0.0, 1.0)]
    corners = np.array([(sx * tx, sy * ty, -1.0) for sx in (-1, 1) for sy in (-1, 1)])
    body_from_cam = np.zeros(9)
    mujoco.mju_quat2Mat(body_from_cam, m.cam_quat[cam])
    for axis in np.vstack([np.eye(3), -np.eye(3)]):  # the camera body's axes, seen from the camera
        n = body_from_cam.reshape(3, 3).T @ axis
        if np.all(corners @ n < 0.0):
            normals.append(tuple(n))
    out = np.asarray(normals, np.float64)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def geom_min_along(
    gtype: np.ndarray, size: jnp.ndarray, pos: jnp.ndarray, mat: jnp.ndarray, n: jnp.ndarray
) -> jnp.ndarray:
    """min over each geom's points of `x . n`. gtype (G,) static ints, size (G, 3), pos (G, 3), mat (G, 3, 3)
    (columns = the geom's axes), n (..., 3) broadcast against (G, 3). Exact for spheres, capsules,
    cylinders, boxes and ellipsoids."""
    local = jnp.sum(mat * n[..., None], axis=-2)  # n in each geom's frame: (..., G, 3)
    center = jnp.sum(pos * n, -1)
    a = jnp.abs(local)
    out = []
    for g, t in enumerate(np.asarray(gtype).tolist()):
        s, ng = size[g], local[..., g, :]
        if t == mujoco.mjtGeom.mjGEOM_SPHERE:
            ext = s[0] + 0.0 * ng[..., 0]
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            ext = s[1] * a[..., g, 2] + s[0]
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            ext = s[1] * a[..., g, 2] + s[0] * jnp.sqrt(jnp.maximum(1.0 - ng[..., 2] ** 2, 0.0))
        elif t == mujoco.mjtGeom.mjGEOM_BOX:
            ext = jnp.sum(s * a[..., g, :], -1)
        elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            ext = jnp.sqrt(jnp.sum((s * ng) ** 2, -1))
        else:
            raise ValueError(f"geom type {t} has no support function here; allowed: {sorted(_CULLABLE)}")
        out.append(center[..., g] - ext)
    return jnp.stack(out, -1)


def out_of_reach(
    gtype: np.ndarray,
    size: jnp.ndarray,
    normals: jnp.ndarray,
    geom_xpos: jnp.ndarray,
    geom_xmat: jnp.ndarray,
    cam_xpos: jnp.ndarray,
    cam_xmat: jnp.ndarray,
) -> jnp.ndarray:
    """One world: (G,) bool, geom g is out of reach of every camera (C,). `normals` (C, k, 3) in each
    camera's frame (`camera_normals`); the poses as in mjx.Data, already indexed to the geoms and cameras.
    Pure."""
    n_world = jnp.einsum("cij,ckj->cki", cam_xmat, normals)  # (C, k, 3)
    rel = geom_xpos[None, None] - cam_xpos[:, None, None]  # (C, 1, G, 3): the camera at the origin
    gmin = geom_min_along(gtype, size, rel, geom_xmat, n_world[:, :, None, :])  # (C, k, G)
    return jnp.all(jnp.any(gmin >= CULL_MARGIN_M, axis=1), axis=0)


def hidden(*args: jnp.ndarray) -> jnp.ndarray:
    """One world: True iff every geom is out of reach of every camera (the arguments of `out_of_reach`)."""
    return jnp.all(out_of_reach(*args))


def camera_normals(m: mujoco.MjModel, cams: list[int], aspect: float = 1.0) -> np.ndarray | None:
    """(C, k, 3) `separating_normals` of each camera in `cams`, padded to a common k by repeating a camera's
    first normal (a repeated half-space changes no test); None if a camera is not a fovy pinhole."""
    per_cam = [separating_normals(m, c, aspect) for c in cams]
    if not per_cam or any(n is None for n in per_cam):
        return None
    k = max(len(n) for n in per_cam)
    return np.stack([np.concatenate([n, np.repeat(n[:1], k - len(n), axis=0)]) for n in per_cam])


def _strict_ancestors(m: mujoco.MjModel, body: int) -> set[int]:
    out = set()
    b = int(m.body_parentid[body])
    while b > 0:
        out.add(b)
        b = int(m.body_parentid[b])
    return out


def cull_candidates(m: mujoco.MjModel, d: mujoco.MjData, cams: list[int], aspect: float = 1.0) -> np.ndarray:
    """Geom ids to cull for cameras `cams` at pose `d`: the geoms on strict ancestors of every camera's body
    (not the world body), of a type `geom_min_along` supports, out of reach of every camera at `d`. Empty
    if a camera is not a fovy pinhole. `d` needs its kinematics and camera poses (mj_forward)."""
    normals = camera_normals(m, cams, aspect)
    if normals is None:
        return np.zeros(0, np.int32)
    chain = set.intersection(*[_strict_ancestors(m, int(m.cam_bodyid[c])) for c in cams])
    cand = np.array([g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in chain and int(m.geom_type[g]) in _CULLABLE],
                    np.int32)
    if cand.size == 0:
        return cand
    ok = out_of_reach(m.geom_type[cand], jnp.asarray(m.geom_size[cand]), jnp.asarray(normals),
                      jnp.asarray(d.geom_xpos[cand]), jnp.asarray(d.geom_xmat[cand].reshape(-1, 3, 3)),
                      jnp.asarray(d.cam_xpos[cams]), jnp.asarray(d.cam_xmat[cams].reshape(-1, 3, 3)))
    return cand[np.asarray(ok)]
