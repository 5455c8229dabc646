"""Plane->pixel homographies for fixed (exocentric) cameras, and the batched JAX warp.

Owns: calibration from (world xy, pixel) pairs (cv2.findHomography, RANSAC), the exact M of a pinhole
camera over a plane, MuJoCo->OpenCV camera conventions, rescaling/cropping with OpenCV's pixel-centre
rule, H(D) = M T(D) M^-1 and its inverse, and `warp_images`, a bilinear BORDER_REPLICATE backward warp
in jax.numpy (jittable, vmappable; the only jitted-path function here). Host helpers use NumPy float64.

Conventions: M maps homogeneous plane coordinates (x, y, 1) in the robot base frame (metres, at a fixed
height z) to homogeneous pixels (u, v, 1) in OpenCV's convention (pixel centres at integers, u right,
v down). M is normalised so M[2, 2] = 1 where possible.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax.numpy as jnp
import numpy as np

# ------------------------------------------------------------------------------------------------
# Camera models (host, float64).


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """OpenCV 3x3 intrinsics of a MuJoCo camera with vertical field of view `fovy_deg` (degrees).

    MuJoCo uses square pixels (fx = fy) and puts the principal point at the image centre, which in
    OpenCV's pixel-centre convention is ((W - 1) / 2, (H - 1) / 2).
    """
    if not (0.0 < fovy_deg < 180.0):
        raise ValueError(f"fovy_deg={fovy_deg!r} is invalid; allowed: 0 < fovy < 180 degrees")
    if width < 1 or height < 1:
        raise ValueError(f"resolution {width}x{height} is invalid; allowed: positive width and height")
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, look -z) -> OpenCV's


def mujoco_camera_to_opencv(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World->camera (R_wc, t_wc) in OpenCV's convention from MuJoCo's `data.cam_xpos[i]`, `cam_xmat[i]`.

    cam_xmat (9,) or (3, 3) has the camera's axes as columns in world coordinates; a MuJoCo camera
    looks down its -z axis with +y up. OpenCV's camera has x right, y down, z forward, so
    R_cam_in_world = xmat @ diag(1, -1, -1), and X_cam = R_wc @ X_world + t_wc.
    """
    xmat = np.asarray(cam_xmat, np.float64).reshape(3, 3)
    pos = np.asarray(cam_xpos, np.float64).reshape(3)
    r_wc = (xmat @ _MJ_TO_CV).T
    return r_wc, -r_wc @ pos


def camera_plane_homography(K_intr: np.ndarray, R_wc: np.ndarray, t_wc: np.ndarray, z: float) -> np.ndarray:
    """Exact M for the plane Z = z seen by a pinhole camera: q ~ K [r1 r2 (z r3 + t)] (x, y, 1)."""
    K_intr = np.asarray(K_intr, np.float64)
    R_wc = np.asarray(R_wc, np.float64)
    t_wc = np.asarray(t_wc, np.float64).reshape(3)
    m = K_intr @ np.stack([R_wc[:, 0], R_wc[:, 1], z * R_wc[:, 2] + t_wc], axis=1)
    return normalize_homography(m)


def normalize_homography(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, np.float64)
    if abs(m[2, 2]) < 1e-12:
        raise ValueError(f"homography has M[2,2]={m[2, 2]!r}; allowed: nonzero (plane not through camera)")
    return m / m[2, 2]


def rescale_homography(m: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """M' = S M for a resize from src (W, H) to dst (W, H) with OpenCV's rule u' = s (u + 0.5) - 0.5."""
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    s = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return normalize_homography(s @ np.asarray(m, np.float64))


def crop_homography(m: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """M' for the crop image[y0:, x0:] (e.g. SERL's [:, 80:560] crop is x0 = 80, y0 = 0)."""
    c = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    return normalize_homography(c @ np.asarray(m, np.float64))


def learning_homography(m_full: np.ndarray, full_wh: tuple[int, int], image_size: int, cropped: bool) -> np.ndarray:
    """M of a camera calibrated on its full frames (W, H) at the image_size^2 learning resolution: SERL's centred
    square crop first where `cropped` (for 640x480, [:, 80:560]), else the whole frame resized (anisotropic)."""
    w, h = (int(v) for v in full_wh)
    if w < 1 or h < 1 or image_size < 1:
        raise ValueError(f"resolutions {full_wh} -> {image_size} are invalid; allowed: positive sizes")
    m = np.asarray(m_full, np.float64)
    if cropped and w != h:
        s = min(w, h)
        m, w, h = crop_homography(m, (w - s) // 2, (h - s) // 2), s, s
    return rescale_homography(m, (w, h), (image_size, image_size))


def project(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a homography to (n, 2) points (host, float64)."""
    xy = np.asarray(xy, np.float64)
    q = np.concatenate([xy, np.ones_like(xy[:, :1])], 1) @ np.asarray(m, np.float64).T
    return q[:, :2] / q[:, 2:3]


# ------------------------------------------------------------------------------------------------
# Calibration.


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Result of `calibrate_homography`; errors are inlier reprojection distances in pixels."""

    M: np.ndarray
    inliers: np.ndarray  # (n,) bool
    num_inliers: int
    rmse: float
    max_error: float


def calibrate_homography(
    world_xy: np.ndarray, pixels: np.ndarray, ransac_threshold: float = 3.0
) -> Calibration:
    """Fit M (plane xy -> pixel) with cv2.findHomography RANSAC, then least squares on its inliers.

    Needs >= 4 non-collinear pairs; `ransac_threshold` is the inlier reprojection limit in pixels.
    """
    world_xy = np.asarray(world_xy, np.float64)
    pixels = np.asarray(pixels, np.float64)
    if world_xy.ndim != 2 or world_xy.shape[1] != 2 or world_xy.shape != pixels.shape:
        raise ValueError(f"shapes {world_xy.shape} and {pixels.shape} are invalid; allowed: both (n, 2)")
    if len(world_xy) < 4:
        raise ValueError(f"{len(world_xy)} correspondences are too few; allowed: at least 4")
    m, mask = cv2.findHomography(world_xy, pixels, cv2.RANSAC, float(ransac_threshold))
    if m is None:
        raise ValueError("cv2.findHomography found no homography; allowed: >= 4 non-collinear points")
    inl = mask.ravel().astype(bool)
    if inl.sum() >= 4:  # least-squares refit (DLT + Levenberg-Marquardt) on the RANSAC inliers
        m_ls, _ = cv2.findHomography(world_xy[inl], pixels[inl], 0)
        m = m if m_ls is None else m_ls
    m = normalize_homography(m)
    err = np.linalg.norm(project(m, world_xy[inl]) - pixels[inl], axis=1)
    return Calibration(m, inl, int(inl.sum()), float(np.sqrt(np.mean(err**2))), float(err.max()))


# ------------------------------------------------------------------------------------------------
# Shift homographies H(D) = M T(D) M^-1.


def translation_matrix(d: np.ndarray) -> np.ndarray:
    """(..., 3, 3) planar translation T(D) for D of shape (..., 2) (host, float64)."""
    d = np.asarray(d, np.float64)
    t = np.broadcast_to(np.eye(3), d.shape[:-1] + (3, 3)).copy()
    t[..., :2, 2] = d
    return t


def shift_homography(m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """H(D) = M T(D) M^-1 (host float64): maps the pixel of plane point p to that of p + D."""
    m = np.asarray(m, np.float64)
    return m @ translation_matrix(d) @ np.linalg.inv(m)


def inverse_shift_homographies(m: np.ndarray, d: jnp.ndarray) -> jnp.ndarray:
    """H(D)^-1 = M T(-D) M^-1 for D (..., 2), as the exact rank-1 form I - (M[:, :2] D) (M^-1)[2, :].

    Jittable; M is a host constant (float64 inverse taken on the host). The rank-1 form is exactly the
    identity at D = 0, so the untranslated copy is warped bit-exactly.
    """
    m = np.asarray(m, np.float64)
    minv_row = jnp.asarray(np.linalg.inv(m)[2], jnp.float32)
    d = jnp.asarray(d, jnp.float32)
    m2 = jnp.asarray(m[:, :2], jnp.float32)
    col = d[..., :1] * m2[:, 0] + d[..., 1:2] * m2[:, 1]  # (..., 3) = M[:, :2] D, exact f32 (no TF32 matmul)
    return jnp.eye(3, dtype=jnp.float32) - col[..., :, None] * minv_row


def precompute_inverse_homographies(m: np.ndarray, displacements: np.ndarray) -> np.ndarray:
    """(n, 3, 3) float32 table of H(D_k)^-1 for fixed world-plane displacements (n, 2), float64 on host."""
    m = np.asarray(m, np.float64)
    col = np.asarray(displacements, np.float64) @ m[:, :2].T
    return (np.eye(3) - col[:, :, None] * np.linalg.inv(m)[2][None, None, :]).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# The warp (jax.numpy; jit/vmap friendly).


def warp_images(images: jnp.ndarray, h_inv: jnp.ndarray) -> jnp.ndarray:
    """Backward bilinear warp with edge replication: out[v, u] = img[H^-1 (u, v, 1)].

    images (..., H, W, C) uint8 or float; h_inv (..., 3, 3) maps output pixels to source pixels
    (OpenCV's WARP_INVERSE_MAP meaning). Exact float bilinear; uint8 output is rounded to nearest.
    """
    h, w = images.shape[-3], images.shape[-2]
    batch = images.shape[:-3]
    vv, uu = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    u, v = uu.ravel(), vv.ravel()
    hm = h_inv.astype(jnp.float32)[..., None]  # (..., 3, 3, 1); elementwise, not a matmul: GPUs would
    src = hm[..., 0, :] * u + hm[..., 1, :] * v + hm[..., 2, :]  # use TF32 (0.1 px at the far edge)
    den = src[..., 2, :]
    den = jnp.where(jnp.abs(den) < 1e-8, 1e-8, den)
    # Clamp far-away sources first (replicate makes them equal to the clamped ones; avoids int overflow).
    x = jnp.clip(src[..., 0, :] / den, -2.0, w + 1.0)
    y = jnp.clip(src[..., 1, :] / den, -2.0, h + 1.0)
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0f)[..., None], (y - y0f)[..., None]
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    xa, xb = jnp.clip(x0, 0, w - 1), jnp.clip(x0 + 1, 0, w - 1)
    ya, yb = jnp.clip(y0, 0, h - 1), jnp.clip(y0 + 1, 0, h - 1)
    flat = images.reshape(batch + (h * w, images.shape[-1]))

    def tap(yi: jnp.ndarray, xi: jnp.ndarray) -> jnp.ndarray:
        return jnp.take_along_axis(flat, (yi * w + xi)[..., None], axis=-2).astype(jnp.float32)

    top = tap(ya, xa) * (1.0 - fx) + tap(ya, xb) * fx
    bot = tap(yb, xa) * (1.0 - fx) + tap(yb, xb) * fx
    out = top * (1.0 - fy) + bot * fy
    if images.dtype == jnp.uint8:
        out = jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)
    else:
        out = out.astype(images.dtype)
    return out.reshape(images.shape)
