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

    timeout 300 python benchmarks/homography_fidelity.py --device-tag cpu
Writes benchmarks/results/homography_fidelity_<device-tag>.json (atomically), the 3x3 shift picture
(K=3, W=0.3) homography_fidelity_shift_grid.png and the error-vs-|D| plot homography_fidelity_plot.png.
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
    """RGB (the env's `render_batch`) and planar depth (our own context) of one state, camera shifted per world."""

    def __init__(self, res: int, chunk: int, seed: int, textured: bool = False, env: Any = None) -> None:
        from mujoco import mjx

        from symmgrid_mjx.envs import EnvConfig, make_env

        self.mjx = mjx
        self.chunk = chunk
        self.textured = textured
        self.env = env or make_env(EnvConfig(task="peg_insert", image_size=res, cameras=("front",)), num_worlds=chunk)
        m = self.env.mj_model
        self.mx = self.env.mx
        if textured:  # same scene, a 5 cm checker on the table: plane content the warp must move exactly
            m = _textured_table_model()
            self.mx = mjx.put_model(m, impl="warp")
        self.cam = m.camera("front").id
        self.fovy = float(m.cam_fovy[self.cam])
        keys = jnp.stack([jax.random.PRNGKey(seed)] * chunk)
        self.data, _ = jax.jit(jax.vmap(self.env.physics_reset))(keys)  # the same state in every world
        self.cam_xpos = np.asarray(self.data.cam_xpos[0, self.cam], np.float64)
        self.cam_xmat = np.asarray(self.data.cam_xmat[0, self.cam], np.float64)
        self._rc = mjx.create_render_context(
            m, nworld=chunk, cam_res=(res, res), render_rgb=textured, render_depth=True,
            cam_active=["front"], use_shadows=False,
        )
        self._render = jax.jit(self._render_impl)

    def _render_impl(self, d: Any) -> tuple[jnp.ndarray, jnp.ndarray]:
        rc = self._rc.pytree()
        packed, depth, _ = self.mjx.render(self.mx, self.mjx.refit_bvh(self.mx, d, rc), rc)
        res = self.env.config.image_size
        depth = depth[..., : res * res].reshape(depth.shape[:-1] + (res, res))
        if self.textured:
            chans = [(packed[..., : res * res] >> sh) & 0xFF for sh in (16, 8, 0)]  # packed ABGR -> R, G, B
            rgb = jnp.stack(chans, -1).astype(jnp.uint8).reshape(depth.shape + (3,))
        else:
            rgb = self.env.render_batch(d)[1]["front"]  # the env's own camera path
        return rgb, depth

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

    def render(self, disp: np.ndarray, scene: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(n, H, W, 3) uint8 and (n, H, W) depth for n displacements, in chunks of `self.chunk` worlds."""
        rgbs, deps = [], []
        for i in range(0, len(disp), self.chunk):
            part = np.zeros((self.chunk, 2))
            n = min(self.chunk, len(disp) - i)
            part[:n] = disp[i : i + n]
            d = self.scene_moved(part) if scene else self.camera_moved(part)
            rgb, dep = self._render(d)
            rgbs.append(np.asarray(rgb)[:n])
            deps.append(np.asarray(dep)[:n])
        return np.concatenate(rgbs), np.concatenate(deps)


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


def plane_depth(k_intr: np.ndarray, r_wc: np.ndarray, t_wc: np.ndarray, res: int) -> np.ndarray:
    """Planar (optical-axis) depth of the z = 0 plane for every pixel (inf where the ray misses it)."""
    vv, uu = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64), indexing="ij")
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(k_intr).T  # camera frame, z = 1
    centre = -r_wc.T @ t_wc
    dz = rays @ r_wc[:, 2]  # world z-component of R_cw @ ray (R_cw = R_wc^T)
    with np.errstate(divide="ignore"):
        s = -centre[2] / dz
    return np.where(s > 0, s, np.inf)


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
    vv, uu = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64), indexing="ij")
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(res * res)], 0)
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
        hinv64 = np.stack([np.linalg.inv(m @ np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]]) @ np.linalg.inv(m))
                           for dx, dy in t])
        src = hinv64 @ pix
        sx, sy = src[:, 0] / src[:, 2], src[:, 1] / src[:, 2]
        inside = ((sx >= 0) & (sx <= res - 1) & (sy >= 0) & (sy <= res - 1)).reshape(n, res, res)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--K", default="3,9,27", help="comma-separated grid sizes")
    ap.add_argument("--W", default="0.1,0.175,0.3", help="comma-separated workspace widths (m)")
    ap.add_argument("--k27-sample", type=int, default=0, help="uniform random subsample of copies for K >= 27; 0 = all")
    ap.add_argument("--chunk", type=int, default=243, help="worlds per render call")
    ap.add_argument("--seed", type=int, default=0, help="reset seed of the rendered state")
    ap.add_argument("--plane-tol", type=float, default=0.0005, help="depth tolerance (m) of the table-plane mask")
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--no-textured", dest="textured", action="store_false",
                    help="skip the checker-textured-table variant")
    args = ap.parse_args()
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
    out = RESULTS / f"homography_fidelity_{tag}.json"
    atomic_write_bytes(out, json.dumps(doc, indent=1).encode())
    print(f"wrote {out}", flush=True)
    if not args.no_plots:
        _plots(ev["shift_pic"], ev["per_copy"], ws, None if ev_tex is None else ev_tex["per_copy"])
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
