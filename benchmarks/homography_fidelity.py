"""Homography fidelity: the warped fixed-camera image H(D) vs a render of the truly translated scene.

Peg-insertion scene (one reset state, every world the same) seen by the fixed `front` camera. For each
grid translation D of SymmGrid's K x K grid (width W; D applied directly as a world-plane displacement
in the robot base frame, i.e. the grid's frame="base"):
  warped = warp_images(I_0, H(D)^-1), H(D) = M T(D) M^-1, M exact for the table plane z = 0 from the
           camera's intrinsics (fovy) and pose;
  truth  = the same state rendered with the front camera at cam_xpos - (dx, dy, 0) (cam_xmat unchanged),
           which equals moving the whole scene by +D (checked once against moving every geom by +D).
One displacement per world, so a chunk of the grid renders in one `mjx.render` call. The table-plane
mask is the set of pixels whose rendered planar depth (a depth render from our own render context)
equals the analytic depth of the z = 0 plane along that pixel's ray (within --plane-tol m); the median
residual on it cross-checks M's intrinsics, pixel-centre convention and pose against the renderer.
Border-replicated = pixels whose source H(D)^-1 q lies outside the image (`warp_sources`, as the relocation mode).

    timeout 300 python benchmarks/homography_fidelity.py --device-tag cpu
Writes benchmarks/results/homography_fidelity_<device-tag>.json (atomically), the 3x3 shift picture
(K=3, W=0.3) homography_fidelity_shift_grid.png and the error-vs-|D| plot homography_fidelity_plot.png.

`--task object_relocation` (issue 39): the relocation scene's front camera as training renders and warps it (the
squashed 4:3 camera of `envs.assets.compile_scene`, rendered by the env's own `render_batch`; M =
`training.config.fixed_camera_homography(task, "front", res)`, the very M `TrainConfig` puts in
`symmetry.exo_homographies`, exact on the trays' floor z = `homography_plane_z`), at both reset states (ball
resting in tray 0, robot above it; the same for tray 1), for K in {1, 3, 9, 27} x W in {0.1, 0.175, 0.3}, every
copy of each grid. Pixel classes come from a segmentation render of our own context (`mjx.render_with_segmentation`,
geom id per pixel): ball and trays = pixels where the truth or the warped image shows them (the warped one by
the D = 0 segmentation sampled at each pixel's source, nearest, edge-replicated), table and arm = the truth's;
tray floor = the truth's pixels on the homography plane (planar depth, as the peg's table mask). Edge-replicated =
pixels whose source H(D)^-1 q lies outside the image. Pooled over both states. Then the buffer turnover of the
`robot` regime (study.grid.REGIMES["robot"]: 3.6M virtual entries, FIFO, 1 world, the loop's 10,020 env
steps; also --capacity-unit real): the project's `buffer.replay` (`ReplaySpec.create` as `training.programs`
sizes it, `init` with `training.programs.online_capacities`, `insert(..., active=owner == p)` per policy as
`collect_step` does) fed one state-only transition per env step (its state's first entry the step index), with
the owner, done and reset-step (invalid) flags of the real env: the scripted expert run reset-free in one world
(MuJoCo C physics; every episode a success, so the directions alternate), its measured episodes repeated to the
step budget; and the structural other extreme, a forward policy that never succeeds (the direction never flips:
every 100-step episode is forward's). No figure (the results folder is capped at 32 files).

    timeout 420 python benchmarks/homography_fidelity.py --task object_relocation --device-tag cpu
Writes benchmarks/results/homography_fidelity_object_relocation_<device-tag>.json (atomically).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from _common import atomic_write_bytes, header

RESULTS = Path(__file__).resolve().parent / "results"




def _savefig(fig: Any, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


class Renderer:
    """RGB (the env's `render_batch`) and planar depth (our own context) of one state, camera shifted per world;
    with `seg`, also the geom id of every pixel (the same context, `mjx.render_with_segmentation`)."""

    def __init__(self, res: int, chunk: int, seed: int, textured: bool = False, env: Any = None,
                 task: str = "peg_insert", tray: int | None = None, seg: bool = False) -> None:
        from mujoco import mjx

        from symmgrid_mjx.envs import EnvConfig, make_env

        self.mjx = mjx
        self.chunk = chunk
        self.textured = textured
        self.seg = seg
        self.env = env or make_env(EnvConfig(task=task, image_size=res, cameras=("front",)), num_worlds=chunk)
        m = self.env.mj_model
        self.mx = self.env.mx
        if textured:  # same scene, a 5 cm checker on the table: plane content the warp must move exactly
            m = _textured_table_model()
            self.mx = mjx.put_model(m, impl="warp")
        self.cam = m.camera("front").id
        self.fovy = float(m.cam_fovy[self.cam])
        self._keys = jnp.stack([jax.random.PRNGKey(seed)] * chunk)
        self.set_state(tray)
        self._rc = mjx.create_render_context(
            m, nworld=chunk, cam_res=(res, res), render_rgb=textured, render_depth=True,
            cam_active=["front"], use_shadows=False, **({"render_seg": True} if seg else {}),
        )
        self._render = jax.jit(self._render_impl)

    def set_state(self, tray: int | None = None) -> None:
        """The reset state (the same in every world) of the seed, on tray `tray` (a task with trays)."""
        if tray is None:
            self.data, _ = jax.jit(jax.vmap(self.env.physics_reset))(self._keys)  # the same state in every world
        else:
            trays = jnp.full((self.chunk,), tray, jnp.int32)
            self.data, _ = jax.jit(jax.vmap(self.env.physics_reset))(self._keys, trays)
        self.cam_xpos = np.asarray(self.data.cam_xpos[0, self.cam], np.float64)
        self.cam_xmat = np.asarray(self.data.cam_xmat[0, self.cam], np.float64)

    def _render_impl(self, d: Any) -> tuple[jnp.ndarray, ...]:
        rc = self._rc.pytree()
        d_bvh = self.mjx.refit_bvh(self.mx, d, rc)
        res = self.env.config.image_size
        if self.seg:
            packed, depth, seg, _ = self.mjx.render_with_segmentation(self.mx, d_bvh, rc)
            seg = seg[..., : res * res, 0].reshape(seg.shape[:-2] + (res, res))  # geom id, -1 background
        else:
            packed, depth, _ = self.mjx.render(self.mx, d_bvh, rc)
        depth = depth[..., : res * res].reshape(depth.shape[:-1] + (res, res))
        if self.textured:
            chans = [(packed[..., : res * res] >> sh) & 0xFF for sh in (16, 8, 0)]  # packed ABGR -> R, G, B
            rgb = jnp.stack(chans, -1).astype(jnp.uint8).reshape(depth.shape + (3,))
        else:
            rgb = self.env.render_batch(d)[1]["front"]  # the env's own camera path
        return (rgb, depth, seg) if self.seg else (rgb, depth)

    def camera_moved(self, disp: np.ndarray) -> Any:
        """Batched Data with world i's front camera at cam_xpos - (disp[i], 0)."""
        sh = jnp.zeros((self.chunk, 3), jnp.float32).at[:, :2].set(jnp.asarray(disp, jnp.float32))
        return self.data.replace(cam_xpos=self.data.cam_xpos.at[:, self.cam].add(-sh))

    def scene_moved(self, disp: np.ndarray) -> Any:
        """Batched Data with every geom (arm, peg, board, table) and light of world i moved by (disp[i], 0)."""
        d = self.data
        sh = jnp.zeros((self.chunk, 3), jnp.float32).at[:, :2].set(jnp.asarray(disp, jnp.float32))
        impl = d._impl.replace(light_xpos=d._impl.light_xpos + sh[:, None])
        return d.replace(geom_xpos=d.geom_xpos + sh[:, None], xpos=d.xpos + sh[:, None], _impl=impl)

    def render(self, disp: np.ndarray, scene: bool = False) -> tuple[np.ndarray, ...]:
        """(n, H, W, 3) uint8 and (n, H, W) depth (and with `seg` (n, H, W) geom ids) for n displacements, in
        chunks of `self.chunk` worlds."""
        parts: list[list[np.ndarray]] = []
        for i in range(0, len(disp), self.chunk):
            part = np.zeros((self.chunk, 2))
            n = min(self.chunk, len(disp) - i)
            part[:n] = disp[i : i + n]
            d = self.scene_moved(part) if scene else self.camera_moved(part)
            outs = self._render(d)
            parts = parts or [[] for _ in outs]
            for acc, o in zip(parts, outs, strict=True):
                acc.append(np.asarray(o)[:n])
        return tuple(np.concatenate(acc) for acc in parts)


def _textured_table_model() -> Any:
    """The peg scene (as `assets.compile_scene`) with a 5 cm grey checker texture on the table."""
    import warnings

    import mujoco

    from symmgrid_mjx.envs import assets

    root = assets.asset_dir()
    spec = mujoco.MjSpec.from_file(str(root / "peg_insert.xml"))
    tspec = mujoco.MjSpec.from_file(str(root / "peg_insert_tool.xml"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spec.site("tcp").attach_body(tspec.worldbody.first_body(), "tool/", "")
    spec.add_texture(name="checker", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.7, 0.65, 0.6], rgb2=[0.35, 0.32, 0.3], width=64, height=64)
    mat = spec.add_material(name="checker_mat", texrepeat=[22, 22])  # 2.2 m table / 22 = 10 cm per 2 squares
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "checker"
    spec.geom("table").material = "checker_mat"
    spec.geom("table").rgba = [1, 1, 1, 1]
    return spec.compile()


def plane_depth(k_intr: np.ndarray, r_wc: np.ndarray, t_wc: np.ndarray, res: int, z: float = 0.0) -> np.ndarray:
    """Planar (optical-axis) depth of the plane at height z for every pixel (inf where the ray misses it)."""
    vv, uu = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64), indexing="ij")
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(k_intr).T  # camera frame, z = 1
    centre = -r_wc.T @ t_wc
    dz = rays @ r_wc[:, 2]  # world z-component of R_cw @ ray (R_cw = R_wc^T)
    with np.errstate(divide="ignore"):
        s = (z - centre[2]) / dz
    return np.where(s > 0, s, np.inf)


SOURCE_TOL_PX = 1e-6  # a source this close outside the image reads the edge pixel anyway (bilinear taps clamp)


def warp_sources(m: np.ndarray, t: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each output pixel's source under each copy's H(D)^-1, in float64, and whether it lies inside the image.

    H(D)^-1 = M T(-D) M^-1 = I - (M[:, :2] D) (M^-1)[2, :] (the rank-1 form the warp uses): exactly the identity at
    D = 0, so the untranslated copy replicates nothing (inverting M T(D) M^-1 numerically instead leaves roundoff
    that counts ~1% of edge pixels as outside even at D = 0). Returns sx, sy (n, H W) and inside (n, H, W); the
    border-replicated pixels are ~inside."""
    t = np.asarray(t, np.float64).reshape(-1, 2)
    n = len(t)
    vv, uu = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64), indexing="ij")
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(res * res)], 0)
    hinv64 = np.eye(3) - (t @ m[:, :2].T)[:, :, None] * np.linalg.inv(m)[2][None, None, :]
    src = hinv64 @ pix  # (n, 3, H W)
    sx, sy = src[:, 0] / src[:, 2], src[:, 1] / src[:, 2]
    lo, hi = -SOURCE_TOL_PX, res - 1 + SOURCE_TOL_PX
    inside = ((sx >= lo) & (sx <= hi) & (sy >= lo) & (sy <= hi)).reshape(n, res, res)
    return sx, sy, inside


def psnr(mse: float) -> float:
    return float("inf") if mse <= 0 else float(10.0 * np.log10(255.0**2 / mse))


def evaluate(rend: Renderer, groups: list[Any], m: np.ndarray, geom: tuple[np.ndarray, ...],
             plane_tol: float) -> dict[str, Any]:
    """Render every copy's truth, warp the D = 0 render, and compare (one row per (K, W) group)."""
    from symmgrid_mjx.symmetry.homography import inverse_shift_homographies, warp_images

    k_intr, r_wc, t_wc = geom
    res = rend.env.config.image_size
    zplane = plane_depth(k_intr, r_wc, t_wc, res)
    disp = np.concatenate([np.zeros((1, 2))] + [g[2] for g in groups])
    t0 = time.perf_counter()
    rgb, dep = rend.render(disp)
    render_s = time.perf_counter() - t0
    img0, dep0 = rgb[0], dep[0]

    def table_mask(depth: np.ndarray, zp: np.ndarray) -> np.ndarray:
        return np.abs(depth - zp) < plane_tol

    # Cross-check of M against the renderer: planar depth residual on the table pixels of the base render.
    base_mask = table_mask(dep0, zplane)
    resid = np.abs(dep0 - zplane)[base_mask]
    k_half = k_intr.copy()
    k_half[:2, 2] += 0.5  # the other pixel-centre convention, for contrast
    resid_half = np.abs(dep0 - plane_depth(k_half, r_wc, t_wc, res))[base_mask]
    # Truth plane depth for the camera moved by -D: the camera's height is unchanged, so the analytic plane
    # depth per pixel is the same as at D = 0 (the ray directions do not change either).
    # Check: camera moved by -D == scene moved by +D, on one displacement.
    d_chk = np.array([[0.1, -0.07]])
    rgb_s, _ = rend.render(d_chk, scene=True)
    rgb_c, _ = rend.render(d_chk)
    equiv = {
        "displacement_m": d_chk[0].tolist(),
        "max_abs_diff": int(np.abs(rgb_s[0].astype(int) - rgb_c[0].astype(int)).max()),
        "mae": float(np.abs(rgb_s[0].astype(float) - rgb_c[0].astype(float)).mean()),
        "pixels_differing_frac": float((rgb_s[0] != rgb_c[0]).any(-1).mean()),
    }
    print("camera -D vs scene +D:", equiv, flush=True)
    if not np.array_equal(rgb[0], rend.render(np.zeros((1, 2)))[0][0]):
        raise RuntimeError("the renderer is not deterministic at D = 0; fidelity numbers would be noise")

    # Warp and compare, group by group.
    warp = jax.jit(warp_images)
    rows: list[dict[str, Any]] = []
    per_copy: list[dict[str, Any]] = []
    shift_pic = None
    off = 1
    t_warp = 0.0
    for k, w, t, sub in groups:
        n = len(t)
        truth, tdep = rgb[off : off + n].astype(np.float64), dep[off : off + n]
        off += n
        hinv = np.asarray(inverse_shift_homographies(m, jnp.asarray(t)))
        t0 = time.perf_counter()
        warped = np.asarray(warp(jnp.broadcast_to(jnp.asarray(img0), (n,) + img0.shape), jnp.asarray(hinv)))
        src_table = np.asarray(warp(jnp.broadcast_to(jnp.asarray(base_mask, jnp.float32)[..., None], (n, res, res, 1)),
                                    jnp.asarray(hinv)))[..., 0] > 1.0 - 1e-6
        t_warp += time.perf_counter() - t0
        _, _, inside = warp_sources(m, t, res)
        border = ~inside
        plane = table_mask(tdep, zplane[None])
        valid = plane & src_table & inside  # both ends on the table, inside the image: H is exact there
        se = (warped.astype(np.float64) - truth) ** 2
        ae = np.abs(warped.astype(np.float64) - truth)

        def masked(a: np.ndarray, mk: np.ndarray) -> float:
            cnt = mk.sum() * 3
            return float((a * mk[..., None]).sum() / cnt) if cnt else float("nan")

        row = {
            "K": k, "W": w, "copies": n, "copies_used": sub,
            "max_abs_D_m": float(np.abs(t).max()),
            "mae_all": float(ae.mean()), "psnr_all": psnr(float(se.mean())),
            "mae_plane": masked(ae, plane), "psnr_plane": psnr(masked(se, plane)),
            "mae_plane_exact": masked(ae, valid), "psnr_plane_exact": psnr(masked(se, valid)),
            "mae_offplane": masked(ae, ~plane), "psnr_offplane": psnr(masked(se, ~plane)),
            "mae_border": masked(ae, border),
            "border_replicate_frac": float(border.mean()),
            "plane_frac": float(plane.mean()),
            "plane_exact_frac": float(valid.mean()),
            "mae_all_excl_identity": float(ae[np.abs(t).sum(1) > 0].mean()) if (np.abs(t).sum(1) > 0).any() else 0.0,
        }
        rows.append(row)
        print({kk: (round(v, 4) if isinstance(v, float) else v) for kk, v in row.items()}, flush=True)
        for i in range(n):
            per_copy.append({
                "K": k, "W": w, "dx": float(t[i, 0]), "dy": float(t[i, 1]),
                "mae_all": float(ae[i].mean()), "mae_plane": masked(ae[i : i + 1], plane[i : i + 1]),
                "border_frac": float(border[i].mean()),
            })
        if k == 3 and abs(w - 0.3) < 1e-9:
            shift_pic = (t, warped, truth.astype(np.uint8), ae.mean((1, 2, 3)))

    return {
        "rows": rows, "per_copy": per_copy, "shift_pic": shift_pic,
        "m_vs_renderer_depth_residual_m": {
            "median": float(np.median(resid)), "p99": float(np.percentile(resid, 99)), "max": float(resid.max()),
            "table_pixels": int(base_mask.sum()),
            "median_if_principal_point_shifted_half_px": float(np.median(resid_half)),
        },
        "camera_move_equals_scene_move": equiv,
        "render_s": render_s, "warp_s": t_warp, "renders": int(len(disp)),
    }


# ------------------------------------------------------------------------------------------------
# Object relocation (issue 39): the squashed front camera at both reset states, and buffer turnover.

RELOCATION = "object_relocation"
MASKS = ("all", "ball", "trays", "objects", "plane", "plane_exact", "offplane", "table", "arm", "border")
MAX_COPIES_PER_CHUNK = 243  # copies compared at once (bounds the host memory of one K = 27 grid)


def geom_classes(m: Any) -> dict[str, np.ndarray]:
    """Geom ids of the relocation scene's pixel classes: the ball, the trays (floors and walls), the table and
    the arm (every other geom: the robot's)."""
    names = [m.geom(i).name for i in range(m.ngeom)]
    ball, table = np.array([names.index("ball")]), np.array([names.index("table")])
    trays = np.array([i for i, n in enumerate(names) if n.startswith("tray")])
    taken = {*ball.tolist(), *trays.tolist(), *table.tolist()}
    arm = np.array([i for i in range(m.ngeom) if i not in taken])
    return {"ball": ball, "trays": trays, "table": table, "arm": arm}


class _Sums:
    """Per-mask sums of |error| and error^2 (over channels) and pixel counts, over copies and states."""

    def __init__(self) -> None:
        self.ae = dict.fromkeys(MASKS, 0)
        self.se = dict.fromkeys(MASKS, 0)
        self.px = dict.fromkeys(MASKS, 0)
        self.obj_border = self.ball_truth = self.copies = self.moved_ae = self.moved_px = 0

    def add(self, other: _Sums) -> None:
        for k in MASKS:
            self.ae[k] += other.ae[k]
            self.se[k] += other.se[k]
            self.px[k] += other.px[k]
        for k in ("obj_border", "ball_truth", "copies", "moved_ae", "moved_px"):
            setattr(self, k, getattr(self, k) + getattr(other, k))

    def row(self) -> dict[str, Any]:
        def mae(k: str) -> float:
            return float(self.ae[k] / (3 * self.px[k])) if self.px[k] else float("nan")

        def ps(k: str) -> float:
            return psnr(float(self.se[k] / (3 * self.px[k]))) if self.px[k] else float("nan")

        total = self.px["all"]
        out: dict[str, Any] = {f"mae_{k}": mae(k) for k in MASKS if k != "border"}
        out.update({"psnr_all": ps("all"), "psnr_objects": ps("objects"), "psnr_plane": ps("plane"),
                    "mae_border": mae("border"),
                    "border_replicate_frac": float(self.px["border"] / total),
                    "objects_border_frac": float(self.obj_border / self.px["objects"]) if self.px["objects"] else 0.0,
                    **{f"{k}_frac": float(self.px[k] / total) for k in ("ball", "trays", "plane", "table", "arm")},
                    "ball_truth_px_per_copy": float(self.ball_truth / self.copies),
                    "mae_all_excl_identity": float(self.moved_ae / (3 * self.moved_px)) if self.moved_px else 0.0})
        return out


def compare_chunk(img0: np.ndarray, seg0: np.ndarray, plane0: np.ndarray, truth: np.ndarray, tdep: np.ndarray,
                  tseg: np.ndarray, t: np.ndarray, m: np.ndarray, zplane: np.ndarray, plane_tol: float,
                  classes: dict[str, np.ndarray], warp: Any) -> _Sums:
    """Warp the D = 0 render by each copy's H(D)^-1 (the training's warp), compare with the rendered truths."""
    from symmgrid_mjx.symmetry.homography import inverse_shift_homographies

    n, res = len(t), img0.shape[0]
    hinv = jnp.asarray(inverse_shift_homographies(m, jnp.asarray(t)))
    warped = np.asarray(warp(jnp.broadcast_to(jnp.asarray(img0), (n,) + img0.shape), hinv))
    src_plane = np.asarray(warp(jnp.broadcast_to(jnp.asarray(plane0, jnp.float32)[..., None], (n, res, res, 1)),
                                hinv))[..., 0] > 1.0 - 1e-6
    sx, sy, inside = warp_sources(m, t, res)  # each output pixel's source (float64), inside the image
    xi = np.clip(np.rint(sx), 0, res - 1).astype(np.int64)
    yi = np.clip(np.rint(sy), 0, res - 1).astype(np.int64)
    wseg = seg0[yi, xi].reshape(n, res, res)  # what the warped image shows there (nearest, edge-replicated)
    ae3 = np.abs(warped.astype(np.int16) - truth.astype(np.int16))
    ae = ae3.sum(-1, dtype=np.int64)
    se = (ae3.astype(np.int64) ** 2).sum(-1)
    ball = np.isin(tseg, classes["ball"]) | np.isin(wseg, classes["ball"])
    trays = np.isin(tseg, classes["trays"]) | np.isin(wseg, classes["trays"])
    plane = np.abs(tdep - zplane[None]) < plane_tol  # the truth's pixels on the homography plane (tray floors)
    masks = {"all": np.ones_like(ball), "ball": ball, "trays": trays, "objects": ball | trays, "plane": plane,
             "plane_exact": plane & src_plane & inside, "offplane": ~plane,
             "table": np.isin(tseg, classes["table"]), "arm": np.isin(tseg, classes["arm"]), "border": ~inside}
    out = _Sums()
    for k, mk in masks.items():
        out.ae[k], out.se[k], out.px[k] = int(ae[mk].sum()), int(se[mk].sum()), int(mk.sum())
    out.obj_border = int((masks["objects"] & ~inside).sum())
    out.ball_truth = int(np.isin(tseg, classes["ball"]).sum())
    out.copies = n
    moved = np.abs(t).sum(1) > 0
    out.moved_ae, out.moved_px = int(ae[moved].sum()), int(moved.sum() * res * res)
    return out


def evaluate_relocation(rend: Renderer, groups: list[Any], m: np.ndarray, geo: Any, trays: list[int],
                        plane_tol: float) -> dict[str, Any]:
    """Every copy's truth against the warp, at each reset state; rows per (K, W), pooled over the states."""
    from symmgrid_mjx.symmetry.homography import camera_plane_homography, intrinsics_from_fovy, warp_images

    res = rend.env.config.image_size
    classes = geom_classes(rend.env.mj_model)
    r_wc, t_wc = geo.opencv_pose()
    zplane = plane_depth(geo.intrinsics, r_wc, t_wc, res, geo.plane_z)
    disp = np.concatenate([np.zeros((1, 2))] + [g[2] for g in groups])
    warp = jax.jit(warp_images)
    pooled = [_Sums() for _ in groups]
    per_state, checks = [], []
    render_s = compare_s = 0.0
    for tray in trays:
        rend.set_state(tray)
        if not (np.allclose(rend.cam_xpos, geo.xpos, atol=1e-6) and np.allclose(rend.cam_xmat, geo.xmat, atol=1e-6)):
            raise RuntimeError("the env's front camera is not where fixed_camera_geometry puts it")
        t0 = time.perf_counter()
        rgb, dep, seg = rend.render(disp)
        render_s += time.perf_counter() - t0
        img0, dep0, seg0 = rgb[0], dep[0], seg[0]
        if not np.array_equal(rgb[0], rend.render(np.zeros((1, 2)))[0][0]):
            raise RuntimeError("the renderer is not deterministic at D = 0; fidelity numbers would be noise")
        plane0 = np.abs(dep0 - zplane) < plane_tol
        resid = np.abs(dep0 - zplane)[plane0]
        d_chk = np.array([[0.1, -0.07]])
        rgb_s, rgb_c = rend.render(d_chk, scene=True)[0][0], rend.render(d_chk)[0][0]
        check = {
            "tray": tray,
            "m_vs_renderer_depth_residual_m": {
                "median": float(np.median(resid)), "p99": float(np.percentile(resid, 99)), "max": float(resid.max()),
                "plane_pixels": int(plane0.sum()),
            },
            "camera_move_equals_scene_move": {
                "displacement_m": d_chk[0].tolist(),
                "max_abs_diff": int(np.abs(rgb_s.astype(int) - rgb_c.astype(int)).max()),
                "pixels_differing_frac": float((rgb_s != rgb_c).any(-1).mean()),
            },
            "pixels_at_D0": {k: int(np.isin(seg0, v).sum()) for k, v in classes.items()},
        }
        # Contrast: the M of an unsquashed camera (square pixels, fx = fy) on the same renders.
        gi = next((i for i in reversed(range(len(groups))) if groups[i][0] == 3), None)  # K = 3, widest W
        if gi is not None:
            k, w, t, _ = groups[gi]
            j = slice(1 + sum(len(g[2]) for g in groups[:gi]), 1 + sum(len(g[2]) for g in groups[: gi + 1]))
            m_sq = camera_plane_homography(intrinsics_from_fovy(rend.fovy, res, res), r_wc, t_wc, geo.plane_z)
            args = (img0, seg0, plane0, rgb[j], dep[j], seg[j], t)
            rows = {name: compare_chunk(*args, mm, zplane, plane_tol, classes, warp).row()
                    for name, mm in (("training_M", m), ("unsquashed_M", m_sq))}
            check["M_contrast"] = {"K": k, "W": w, **{f"{name}_{key}": r[key] for name, r in rows.items()
                                                      for key in ("mae_all", "mae_objects")}}
        t0 = time.perf_counter()
        off = 1
        for gi, (k, w, t, _) in enumerate(groups):
            sums = _Sums()
            for i in range(0, len(t), MAX_COPIES_PER_CHUNK):
                j = slice(off + i, off + min(i + MAX_COPIES_PER_CHUNK, len(t)))
                sums.add(compare_chunk(img0, seg0, plane0, rgb[j], dep[j], seg[j], t[i : i + MAX_COPIES_PER_CHUNK], m,
                                       zplane, plane_tol, classes, warp))
            off += len(t)
            pooled[gi].add(sums)
            per_state.append({"tray": tray, "K": k, "W": w, **sums.row()})
        compare_s += time.perf_counter() - t0
        checks.append(check)
        print(f"tray {tray}:", check, flush=True)
    rows = []
    for (k, w, t, sub), sums in zip(groups, pooled, strict=True):
        row = {"K": k, "W": w, "copies": len(t), "copies_used": sub, "states": len(trays),
               "max_abs_D_m": float(np.abs(t).max()), **sums.row()}
        rows.append(row)
        print({kk: (round(v, 4) if isinstance(v, float) else v) for kk, v in row.items()}, flush=True)
    return {"rows": rows, "per_state": per_state, "checks": checks, "render_s": render_s, "compare_s": compare_s,
            "renders": int(len(disp) * len(trays))}


# Buffer turnover ---------------------------------------------------------------------------------


def robot_regime_config(ks: list[int], width: float, unit: str) -> Any:
    """The `robot` regime's TrainConfig of a relocation study over `ks` (as `python -m symmgrid_mjx study
    --task object_relocation --regime robot` builds it, on a GPU), one row per K, online capacity in `unit`."""
    from symmgrid_mjx.study.grid import StudyConfig
    from symmgrid_mjx.study.runner import train_config

    study = StudyConfig(task=RELOCATION, K=tuple(ks), width=(width,), seeds=1, regime="robot")
    cfg = train_config(study, {"run.capacity_unit": unit}, "gpu")
    return cfg.with_overrides({"run.runs": [(k, width, 0) for k in ks]})


def expert_stream(steps: int, seed: int) -> dict[str, np.ndarray]:
    """Per env step of one reset-free world run by the scripted expert, what `training.programs.collect_step`
    inserts by: the owner (the new state's `task_id`), done, valid (not a reset step), and the truncations."""
    from symmgrid_mjx.envs import BatchedEnv, EnvConfig, make_env
    from symmgrid_mjx.envs.registry import get_task

    be = BatchedEnv(make_env(EnvConfig(task=RELOCATION, cameras=(), impl="c"), num_worlds=1))
    expert = jax.vmap(lambda info, k: get_task(RELOCATION).expert(info, k, 0.05))  # the demos' noise

    def body(st: Any, k: jax.Array) -> tuple[Any, tuple[jax.Array, ...]]:
        k1, k2 = jax.random.split(k)
        st = be.step_worlds(st, expert(st.info, jax.random.split(k1, 1)), jax.random.split(k2, 1))
        return st, (st.info["task_id"][0], st.done[0] > 0, st.info["reset_step"][0] == 0, st.info["truncation"][0] > 0)

    st = be.reset_worlds(jax.random.split(jax.random.PRNGKey(seed), 1), jnp.zeros(1, jnp.int32))  # as init_state
    _, out = jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(st, jax.random.split(jax.random.PRNGKey(seed + 1), steps))
    owner, done, valid, trunc = (np.asarray(x) for x in out)
    return {"owner": owner.astype(np.int32), "done": done, "valid": valid, "truncated": trunc}


def tile_stream(s: dict[str, np.ndarray], total: int) -> dict[str, np.ndarray]:
    """The measured stream to `total` steps: its head up to the first reset step, then the span from there to
    the last reset step that opens an episode of the same direction (whole episodes), repeated."""
    resets = np.flatnonzero(~s["valid"])
    same = [r for r in resets[1:] if s["owner"][r] == s["owner"][resets[0]]] if len(resets) else []
    if not same:
        raise RuntimeError(f"the expert's {len(s['owner'])} steps hold no two episodes of one direction; allowed: "
                           "more --expert-steps")
    a, b = int(resets[0]), int(same[-1])
    reps = -(-(total - a) // (b - a))
    return {k: np.concatenate([v[:a], np.tile(v[a:b], reps)])[:total] for k, v in s.items()}


def never_success_stream(total: int, horizon: int) -> dict[str, np.ndarray]:
    """Structural: a forward policy that never succeeds. Each episode ends by the time limit after `horizon`
    steps, the direction stays (`Env.next_task_id`), and the delayed auto-reset adds one reset step."""
    i = np.arange(total)
    first = i < horizon  # the first episode starts at the initial reset (not inserted)
    phase = (i - horizon) % (horizon + 1)  # later ones: a reset step (phase 0), then `horizon` steps
    done = np.where(first, i == horizon - 1, phase == horizon)
    valid = np.where(first, True, phase != 0)
    return {"owner": np.zeros(total, np.int32), "done": done, "valid": valid, "truncated": done}


def simulate_buffers(cfg: Any, stream: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """The project's replay buffers of every row (K) and policy fed `stream`: a state-only transition whose
    state's first entry is its env step, inserted as `collect_step` inserts (active = owner == policy); per
    (K, policy) the transitions received, held and evicted at the end, and the mean age of the held samplable
    ones."""
    from symmgrid_mjx.buffer import replay
    from symmgrid_mjx.symmetry import TransitionLayout
    from symmgrid_mjx.training import programs

    run, p = cfg.run, 2
    total = len(stream["owner"])
    spec = replay.ReplaySpec.create(  # sized as training.programs.make_setup sizes the online buffers
        TransitionLayout.create(), cfg.symmetry, run.num_worlds,
        replay.real_capacity(run.online_capacity, run.capacity_unit, 1), {}, cfg.agent.network.action_dim,
        max_transitions=cfg.max_transitions())
    caps = programs.online_capacities(cfg)
    states = jax.vmap(lambda c: jax.vmap(lambda _: replay.init(spec, c))(jnp.arange(p)))(jnp.asarray(caps))
    a_dim, s_dim = cfg.agent.network.action_dim, spec.state_dim

    def step(sts: Any, x: dict[str, jax.Array]) -> tuple[Any, None]:
        obs = {"state": jnp.zeros((1, s_dim), jnp.float32).at[0, 0].set(x["step"])}  # the env step in entry 0
        tr = {"observations": obs, "next_observations": obs, "actions": jnp.zeros((1, a_dim)),
              "rewards": jnp.zeros(1), "masks": jnp.ones(1), "dones": x["done"][None],
              "reset_pose": jnp.zeros((1, 7)), "valid": x["valid"][None]}
        ins = jax.vmap(lambda st, i: replay.insert(spec, st, tr, active=(x["owner"] == i)[None]), (0, 0))
        return jax.vmap(lambda st_r: ins(st_r, jnp.arange(p)))(sts), None

    xs = {"step": jnp.arange(total, dtype=jnp.float32), "owner": jnp.asarray(stream["owner"]),
          "done": jnp.asarray(stream["done"]), "valid": jnp.asarray(stream["valid"])}
    states = jax.device_get(jax.jit(lambda s: jax.lax.scan(step, s, xs)[0])(states))
    out = []
    for r, (k, _, _) in enumerate(cfg.rows()):
        for pol in range(p):
            t, oldest = (int(np.asarray(v)[r, pol, 0]) for v in (states.t, states.oldest))
            lim = int(np.asarray(states.lane_limit)[r, pol])
            slots = np.arange(oldest, t) % lim
            steps = np.asarray(states.state)[r, pol, 0, slots, 0]
            valid = np.asarray(states.valid)[r, pol, 0, slots]
            got = np.flatnonzero(stream["owner"] == pol)
            if not np.array_equal(steps, got[len(got) - (t - oldest):].astype(np.float32)):
                raise RuntimeError(f"K={k} policy {pol}: the buffer does not hold its last {t - oldest} transitions")
            ages = total - steps[valid]
            out.append({"K": k, "policy": ("forward", "backward")[pol], "real_capacity": int(caps[r]),
                        "lane_limit": lim, "received": t, "held": t - oldest, "evicted": oldest,
                        "evicted_frac": float(oldest / t) if t else None,
                        "mean_age_steps": float(ages.mean()) if ages.size else None,
                        "oldest_age_steps": float(ages.max()) if ages.size else None})
    return out


def buffer_turnover(ks: list[int], width: float, expert_steps: int, seed: int) -> dict[str, Any]:
    """Buffer turnover of the robot regime for each K, virtual against real capacity, per owner stream."""
    from symmgrid_mjx.robot import serl

    t0 = time.perf_counter()
    cfgs = {u: robot_regime_config(ks, width, u) for u in ("virtual", "real")}
    total = cfgs["virtual"].max_transitions()
    measured = expert_stream(expert_steps, seed)
    ends = np.flatnonzero(measured["done"])
    streams = {"expert": tile_stream(measured, total),
               "never_success": never_success_stream(total, serl.get_task_params(RELOCATION).max_episode_steps)}
    rows = []
    for unit, cfg in cfgs.items():
        for name, s in streams.items():
            for r in simulate_buffers(cfg, s):
                rows.append({"capacity_unit": unit, "stream": name, **r})
    for r in rows:
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}, flush=True)
    run = cfgs["virtual"].run
    return {
        "regime": "robot", "online_capacity": run.online_capacity, "num_worlds": run.num_worlds,
        "env_steps": run.env_steps, "env_steps_inserted": total,
        "streams": {
            "expert": {
                "what": (f"the scripted expert (noise 0.05) reset-free in one world, MuJoCo C physics, {expert_steps} "
                         "steps measured (owner = the new state's task_id, reset steps invalid, as collect_step), "
                         "its whole episodes repeated to the step budget"),
                "measured_steps": expert_steps, "measured_episodes": int(len(ends)),
                "measured_truncations": int(measured["truncated"].sum()),
                "steps_between_episode_ends_mean": (float(np.diff(np.concatenate([[-1], ends])).mean())
                                                    if len(ends) else None),
                "share_of_steps": {d: float((streams["expert"]["owner"] == i).mean())
                                   for i, d in enumerate(("forward", "backward"))},
            },
            "never_success": {
                "what": ("structural: a forward policy that never succeeds; time-limit episodes, the direction "
                         "never flips"),
                "share_of_steps": {"forward": 1.0, "backward": 0.0},
            },
        },
        "age": "env steps from a transition's insert to the end of the run, over the held samplable ones (what a "
               "uniform sample draws from)",
        "rows": rows, "wall_s": time.perf_counter() - t0,
    }


def main_relocation(args: argparse.Namespace, ks: list[int], ws: list[float], tag: str) -> None:
    from symmgrid_mjx.envs import cameras as env_cameras
    from symmgrid_mjx.symmetry.grid import grid_translations
    from symmgrid_mjx.training.config import fixed_camera_homography

    res = args.res
    t_start = time.perf_counter()
    trays = [int(t) for t in args.trays.split(",")]
    m = fixed_camera_homography(RELOCATION, "front", res)  # the M training warps the front camera with
    geo = env_cameras.fixed_camera_geometry(RELOCATION, "front", res)
    cfg = robot_regime_config(ks, ws[0], "virtual")
    m_cfg = np.reshape(dict(cfg.symmetry.exo_homographies)["front"], (3, 3))
    m_same = bool(np.array_equal(m, m_cfg)) if cfg.env.image_size == res else None
    if m_same is False:
        raise RuntimeError("fixed_camera_homography and TrainConfig's exo_homographies disagree on the front M")
    # K = 1 (the one copy D = 0) does not depend on W: once, at the first width.
    groups = [(k, w, grid_translations(k, w), "all") for k in ks for w in ws if k != 1 or w == ws[0]]
    rend = Renderer(res, args.chunk, args.seed, task=RELOCATION, tray=trays[0], seg=True)
    ev = evaluate_relocation(rend, groups, m, geo, trays, args.plane_tol)
    turnover = buffer_turnover(ks, ws[0], args.expert_steps, args.seed) if args.turnover else None
    doc = {
        **header("homography_fidelity_relocation"),
        "task": RELOCATION, "camera": "front (squashed: the whole 4:3 frame resized to the square, fx = 0.75 fy)",
        "resolution": res, "reset_seed": args.seed, "trays": trays, "plane_z_m": geo.plane_z,
        "M": m.tolist(), "M_equals_trainconfig_exo_homography": m_same, "intrinsics": geo.intrinsics.tolist(),
        "displacement_frame": "base (world plane); truth = front camera moved by -D (cam_xmat unchanged)",
        "masks": ("segmentation render (geom ids, our own render context): ball / trays = pixels where the truth or "
                  "the warped image (the D = 0 segmentation at each pixel's source, nearest) shows them; table, arm = "
                  "the truth's; plane = the truth's pixels whose planar depth is the tray floor plane's within "
                  f"{args.plane_tol} m (plane_exact: the warp's source on it too, inside the image); border = source "
                  "outside the image (edge-replicated); rows pooled over every copy and both states"),
        "psnr": "pooled: 10 log10(255^2 / MSE) with MSE over all copies, states, pixels and channels of the row",
        **ev,
        "buffer_turnover": turnover,
        "total_s": time.perf_counter() - t_start,
    }
    args.results_dir.mkdir(parents=True, exist_ok=True)
    out = args.results_dir / f"homography_fidelity_{RELOCATION}_{tag}.json"
    atomic_write_bytes(out, json.dumps(doc, indent=1).encode())
    print(f"wrote {out}", flush=True)
    print(f"total {time.perf_counter() - t_start:.1f} s", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--task", default="peg_insert", choices=("peg_insert", "object_relocation"),
                    help="scene: peg_insert (fixed front camera, one reset state, checker variant) or "
                    "object_relocation (the squashed front camera, both trays' reset states, buffer turnover)")
    ap.add_argument("--K", default=None, help="comma-separated grid sizes (default 3,9,27; relocation 1,3,9,27)")
    ap.add_argument("--W", default="0.1,0.175,0.3", help="comma-separated workspace widths (m)")
    ap.add_argument("--k27-sample", type=int, default=0, help="uniform random subsample of copies for K >= 27; 0 = all")
    ap.add_argument("--chunk", type=int, default=243, help="worlds per render call")
    ap.add_argument("--seed", type=int, default=0, help="reset seed of the rendered state")
    ap.add_argument("--plane-tol", type=float, default=0.0005, help="depth tolerance (m) of the table-plane mask")
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--no-textured", dest="textured", action="store_false",
                    help="skip the checker-textured-table variant")
    ap.add_argument("--trays", default="0,1", help="relocation: the reset states rendered (the ball's start tray)")
    ap.add_argument("--expert-steps", type=int, default=600,
                    help="relocation: env steps of the reset-free expert whose episodes give the owner stream")
    ap.add_argument("--no-turnover", dest="turnover", action="store_false", help="relocation: skip buffer turnover")
    ap.add_argument("--results-dir", type=Path, default=RESULTS, help="relocation: where the JSON goes")
    args = ap.parse_args()
    if args.K is None:
        args.K = "1,3,9,27" if args.task == "object_relocation" else "3,9,27"
    try:
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass
    from symmgrid_mjx.symmetry.grid import grid_translations
    from symmgrid_mjx.symmetry.homography import (
        camera_plane_homography,
        intrinsics_from_fovy,
        mujoco_camera_to_opencv,
    )

    ks = [int(k) for k in args.K.split(",")]
    ws = [float(w) for w in args.W.split(",")]
    tag = args.device_tag or jax.devices()[0].platform
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.task == "object_relocation":
        main_relocation(args, ks, ws, tag)
        return
    res = args.res
    t_start = time.perf_counter()
    rend0 = Renderer(res, args.chunk, args.seed)
    k_intr = intrinsics_from_fovy(rend0.fovy, res, res)
    r_wc, t_wc = mujoco_camera_to_opencv(rend0.cam_xpos, rend0.cam_xmat)
    m = camera_plane_homography(k_intr, r_wc, t_wc, 0.0)

    # Grid copies: (K, W, D) for every requested setting.
    rng = np.random.default_rng(args.seed)
    groups = []
    for k in ks:
        for w in ws:
            t = grid_translations(k, w)
            sub = "all"
            if k >= 27 and 0 < args.k27_sample < len(t):
                t = t[np.sort(rng.choice(len(t), args.k27_sample, replace=False))]
                sub = f"uniform random {args.k27_sample} of {k * k}"
            groups.append((k, w, t, sub))
    rend = rend0
    geom = (k_intr, r_wc, t_wc)
    ev = evaluate(rend, groups, m, geom, args.plane_tol)
    ev_tex = None
    if args.textured:
        print("textured table:", flush=True)
        ev_tex = evaluate(Renderer(res, args.chunk, args.seed, textured=True, env=rend.env), groups, m, geom,
                          args.plane_tol)

    doc = {
        **header("homography_fidelity"),
        "task": "peg_insert",
        "camera": "front",
        "resolution": res,
        "reset_seed": args.seed,
        "plane_z_m": 0.0,
        "displacement_frame": "base (world plane); truth = front camera moved by -D (cam_xmat unchanged)",
        "table_mask": (f"|rendered planar depth - analytic z=0 plane depth| < {args.plane_tol} m, depth from our own "
                       "mjx.create_render_context(render_depth=True); mae_plane on truth-table pixels, "
                       "mae_plane_exact also requires the warp source inside the image and on the table"),
        "psnr": "pooled: 10 log10(255^2 / MSE) with MSE over all copies, pixels and channels of the row",
        "M": m.tolist(),
        "intrinsics": k_intr.tolist(),
        **{k: v for k, v in ev.items() if k != "shift_pic"},
        "textured_table": None if ev_tex is None else {
            "what": "same state and grid, table with a 5 cm grey checker (our own model variant, own render context)",
            **{k: v for k, v in ev_tex.items() if k not in ("shift_pic", "per_copy")},
        },
    }
    if not args.no_plots:
        _plots(ev["shift_pic"], ev["per_copy"], ws, None if ev_tex is None else ev_tex["per_copy"])
        doc["figures"] = [*(["homography_fidelity_shift_grid.png"] if ev["shift_pic"] is not None else []),
                          "homography_fidelity_plot.png"]
    out = RESULTS / f"homography_fidelity_{tag}.json"
    atomic_write_bytes(out, json.dumps(doc, indent=1).encode())
    print(f"wrote {out}", flush=True)
    print(f"total {time.perf_counter() - t_start:.1f} s", flush=True)


def _plots(shift_pic: Any, per_copy: list[dict[str, Any]], ws: list[float],
           per_copy_tex: list[dict[str, Any]] | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if shift_pic is not None:
        t, warped, truth, mae = shift_pic
        fig, axes = plt.subplots(3, 3, figsize=(10, 5.6))
        for idx in range(9):
            i, j = divmod(idx, 3)  # copy i * K + j has offset (x_i, y_j)
            ax = axes[i, j]  # laid out like the image: +x (towards the camera) down, +y right
            sep = np.full((warped.shape[1], 3, 3), 255, np.uint8)
            ax.imshow(np.concatenate([warped[idx], sep, truth[idx]], 1))
            ax.set_title(f"D=({t[idx, 0]:+.2f},{t[idx, 1]:+.2f}) m  MAE {mae[idx]:.1f}", fontsize=8)
            ax.axis("off")
        fig.suptitle("K=3, W=0.3 m: homography-warped (left) vs truly translated render (right), front camera")
        _savefig(fig, RESULTS / "homography_fidelity_shift_grid.png")
        plt.close(fig)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    colors = dict(zip(ws, ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"], strict=False))
    for w in ws:
        pts = [p for p in per_copy if p["W"] == w]
        r = np.hypot([p["dx"] for p in pts], [p["dy"] for p in pts])
        c = colors.get(w, "k")
        a1.scatter(r, [p["mae_all"] for p in pts], s=6, color=c, label=f"all pixels, W={w}")
        a1.scatter(r, [p["mae_plane"] for p in pts], s=6, color=c, marker="x", alpha=0.5, label=f"table plane, W={w}")
        a2.scatter(r, [100 * p["border_frac"] for p in pts], s=6, color=c, label=f"W={w}")
        if per_copy_tex is not None:
            pt = [p for p in per_copy_tex if p["W"] == w]
            a1.scatter(np.hypot([p["dx"] for p in pt], [p["dy"] for p in pt]), [p["mae_plane"] for p in pt],
                       s=6, color=c, marker="^", alpha=0.4, label=f"table plane, checker table, W={w}")
    a1.set_xlabel("|D| (m)")
    a1.set_ylabel("MAE (grey levels, 0-255)")
    a1.set_title("warped vs truly translated, per copy (K = 3, 9, 27)")
    a1.legend(fontsize=7)
    a2.set_xlabel("|D| (m)")
    a2.set_ylabel("pixels replicating the border (%)")
    a2.legend(fontsize=7)
    _savefig(fig, RESULTS / "homography_fidelity_plot.png")
    plt.close(fig)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, RuntimeError) as e:
        sys.exit(f"homography_fidelity: {e}")
