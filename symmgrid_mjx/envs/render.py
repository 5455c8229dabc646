"""The env's cameras: MJX-Warp render contexts, compiled-out shading terms, and hidden-geom culling.

Owns `Cameras`, built once per env on the host: one render context for exactly `num_worlds` worlds with
every shading term that cannot change a pixel of the scene compiled out (`render_features`), and, where
`envs/culling.py` finds geoms no camera ray can reach at the reset pose, a second context without them.
`Cameras.render` (pure, jittable, called inside the env's jitted step) re-proves the culling per world
(`culling_holds`) and draws with the culled context where it holds, else with every geom, so images are
the same either way. `render_all_geoms` and `render_culled` draw with one context regardless.
"""

from __future__ import annotations

import copy
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from symmgrid_mjx.envs import culling

RENDER_GEOM_GROUPS = (0, 1, 2)  # the geom groups the cameras render (MuJoCo's visible default)
CULLED_GROUP = 5  # culled geoms move here in the culled render context's model copy
CAMERA_CLEARANCE_M = 0.01  # backface culling is compiled out only if every camera is this far outside every geom


def camera_clearance(m: mujoco.MjModel, d: mujoco.MjData) -> float:
    """Smallest signed distance (m) from any camera to any geom surface at `d`'s pose (negative: inside).

    Exact for planes (height above), spheres, capsules, cylinders and boxes; -inf if the model has a geom
    of another type (mesh, ellipsoid, ...), so callers stay conservative.
    """
    best = np.inf
    for c in range(m.ncam):
        for g in range(m.ngeom):
            p = d.geom_xmat[g].reshape(3, 3).T @ (d.cam_xpos[c] - d.geom_xpos[g])
            t, sz = int(m.geom_type[g]), m.geom_size[g]
            if t == mujoco.mjtGeom.mjGEOM_PLANE:
                dist = p[2]
            elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
                dist = np.linalg.norm(p) - sz[0]
            elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
                dist = np.linalg.norm([p[0], p[1], max(abs(p[2]) - sz[1], 0.0)]) - sz[0]
            elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
                r, z = np.hypot(p[0], p[1]) - sz[0], abs(p[2]) - sz[1]
                dist = np.hypot(max(r, 0.0), max(z, 0.0)) + min(max(r, z), 0.0)
            elif t == mujoco.mjtGeom.mjGEOM_BOX:
                q = np.abs(p) - sz
                dist = np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0)
            else:
                return -np.inf
            best = min(best, float(dist))
    return best


def render_features(m: mujoco.MjModel, d: mujoco.MjData | None = None) -> dict[str, bool]:
    """The switches of Warp's render kernel that can change a pixel of `m`.

    Each is a compile-time switch of the megakernel; one that cannot change a pixel here is compiled
    out, so the images are bit-identical and the kernel is cheaper: textures (none), emission (no
    emissive material), specular (all lights' and the headlight's zero), per-light ambient (all zero),
    and backface culling, which drops hits of rays that start inside a geom. Rays start only at cameras
    (no shadows), so culling is compiled out where every camera is at least `CAMERA_CLEARANCE_M` outside
    every geom at pose `d` (the env passes its reset pose). A camera could only enter a geom there by
    penetrating it with its own body; without `d`, culling stays on.
    """
    hl = m.vis.headlight
    specular = bool(np.any(m.light_specular > 0)) or bool(hl.active and np.any(np.asarray(hl.specular) > 0))
    return {
        "use_textures": m.ntex > 0,
        "enable_emission": bool(m.nmat and np.any(m.mat_emission > 0)),
        "enable_specular": specular,
        "enable_per_light_ambient": bool(np.any(m.light_ambient > 0)),
        "enable_backface_culling": d is None or camera_clearance(m, d) < CAMERA_CLEARANCE_M,
    }


class Cameras:
    """The render side of an env: `cameras` of `m` at `res`^2 for `num_worlds` worlds (see module docstring).

    `d_reset` is the host pose that decides the compiled-out terms and the culled geoms (the env's
    nominal reset); `render_devices` (Warp names) makes one context per device for sharded worlds.
    """

    def __init__(
        self,
        m: mujoco.MjModel,
        mx: Any,
        cameras: tuple[str, ...],
        res: int,
        num_worlds: int,
        d_reset: mujoco.MjData,
        render_devices: list[str] | None = None,
    ) -> None:
        self.mx = mx
        self.cameras = tuple(cameras)
        self.res = res
        self.cam_ids = [m.camera(c).id for c in self.cameras]
        self.features = render_features(m, d_reset)
        self._m = m

        def context(mm: mujoco.MjModel) -> Any:
            return mjx.create_render_context(
                mm,
                nworld=num_worlds,
                cam_res=(res, res),
                render_rgb=True,
                render_depth=False,
                cam_active=list(self.cameras),
                use_shadows=False,  # an unseen geom casts no shadow: culling relies on this
                enabled_geom_groups=list(RENDER_GEOM_GROUPS),
                devices=render_devices,
                **self.features,
            )

        from mujoco.mjx.warp import render_context as _wrc

        def rgb_adr(rc: Any) -> list[int]:
            # The context packs the active cameras in `cam_active` order (checked against mujoco.Renderer).
            return [int(a) for a in _wrc.get(rc.pytree()).rgb_adr.numpy()[: len(self.cameras)]]

        self._rc = context(m)
        self._rgb_adr = rgb_adr(self._rc)
        self._rc_culled = None
        self.culled_geoms = culling.cull_candidates(m, d_reset, self.cam_ids)
        if self.culled_geoms.size:
            m_culled = copy.deepcopy(m)
            m_culled.geom_group[self.culled_geoms] = CULLED_GROUP
            self._rc_culled = context(m_culled)
            assert rgb_adr(self._rc_culled) == self._rgb_adr
            self._cull_normals = jnp.asarray(culling.camera_normals(m, self.cam_ids), jnp.float32)

    def culling_holds(self, d: mjx.Data) -> jnp.ndarray:
        """() bool: every culled geom is out of every camera's reach in every world of `d` (leading world
        axis), so the culled render is exact. True when nothing is culled."""
        if not self.culled_geoms.size:
            return jnp.ones((), bool)
        g, c, m = self.culled_geoms, np.asarray(self.cam_ids), self._m
        per_world = jax.vmap(
            lambda gp, gm, cp, cm: culling.hidden(
                m.geom_type[g], jnp.asarray(m.geom_size[g]), self._cull_normals, gp, gm, cp, cm
            )
        )(d.geom_xpos[:, g], d.geom_xmat[:, g], d.cam_xpos[:, c], d.cam_xmat[:, c])
        return jnp.all(per_world)

    def _draw(self, rc: Any, d: mjx.Data) -> tuple[jnp.ndarray, mjx.Data]:
        d = mjx.refit_bvh(self.mx, d, rc.pytree())
        rgb, _, d = mjx.render(self.mx, d, rc.pytree())
        return rgb, d

    def _unpack(self, rgb: jnp.ndarray) -> dict[str, jnp.ndarray]:
        res, images = self.res, {}
        for name, adr in zip(self.cameras, self._rgb_adr, strict=True):
            packed = jax.lax.dynamic_slice_in_dim(rgb, adr, res * res, axis=rgb.ndim - 1)
            chans = [(packed >> s) & 0xFF for s in (16, 8, 0)]  # packed ABGR -> R, G, B
            images[name] = jnp.stack(chans, -1).astype(jnp.uint8).reshape(rgb.shape[:-1] + (res, res, 3))
        return images

    def render(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray], jnp.ndarray]:
        """(d, {camera: (N, H, W, 3) uint8}, () bool: the culled context drew it) for `d` with a leading
        axis of exactly `num_worlds` worlds (call it outside any further vmap)."""
        if self._rc_culled is None:
            d, images = self.render_all_geoms(d)
            return d, images, jnp.zeros((), bool)
        culled = self.culling_holds(d)
        rgb, d = jax.lax.cond(culled, lambda d: self._draw(self._rc_culled, d), lambda d: self._draw(self._rc, d), d)
        return d, self._unpack(rgb), culled

    def render_all_geoms(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray]]:
        """As `render`, always with every geom in the BVH (the fallback where the guard fails)."""
        rgb, d = self._draw(self._rc, d)
        return d, self._unpack(rgb)

    def render_culled(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray]]:
        """As `render`, always without the culled geoms, guard or not (exact only where `culling_holds`)."""
        rgb, d = self._draw(self._rc if self._rc_culled is None else self._rc_culled, d)
        return d, self._unpack(rgb)
