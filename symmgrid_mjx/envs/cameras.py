"""A fixed camera's geometry as the simulation renders it, and renders of calibration markers on a plane.

Owns (host only, NumPy/MuJoCo; nothing here is jitted), for `training` to build the plane->pixel homography M
from (the symmetry layer may not import envs, so M itself is composed there):
- `render_intrinsics`: the OpenCV intrinsics of a MuJoCo camera exactly as MJX-Warp casts its rays (fovy, or
  `sensorsize` + `focal`/`principal` with the sensor cropped to the image's aspect) at a W x H render; fx != fy
  for a squashed camera (`envs.assets._squash_cameras`).
- `stretch_sensor`: a model copy whose camera's sensor is stretched to a W x H image's aspect, so the render
  shows the camera's whole field of view resized to W x H (no crop), as the fake robot serves a squashed one.
- `fixed_camera_geometry`: a task's camera fixed to the world body, its MuJoCo world pose (the same in every
  state) and intrinsics at the env's image size, and `plane_height`: the plane the warp is exact for, a task's
  `homography_plane_z` class attribute (m, base frame) where it declares one (e.g. a tray base), else the top of
  the scene's `table` geom (z = 0 in our scenes).
- `render_marker_centroids`: what a user measures on a real camera. A flat red disc on the plane (the task's
  compiled model, its table geom turned into the disc) is rendered at each of a set of known points (one
  MJX-Warp world per point, the robot at its home pose, so it may hide some) and its centroid detected in the
  image; no projection of the true camera is used, only rendered pixels.

In simulation the render is already the image the policy sees: a square render of a fovy camera is SERL's
centred crop of a 4:3 frame (the wrist cameras, peg and cable's front camera); the relocation's front camera is
squashed, its square render the whole 4:3 frame resized to the square (SERL does not crop it,
franka_bin_relocation.py:82-88). So the sim's M needs no crop or resize step; the robot's is
`symmetry.homography.learning_homography`'s (`cropped=False` for the squashed one). The robot base is the world
origin in our scenes, so world xy = base xy.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import mujoco
import numpy as np

MARKER_RADIUS_M = 0.008
_MARKER_HALF_HEIGHT_M = 0.0002
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, look -z) -> OpenCV's


def camera_id(m: mujoco.MjModel, name: str) -> int:
    """The model's camera `name`; a one-line error naming the model's cameras if there is none."""
    names = [m.camera(i).name for i in range(m.ncam)]
    if name not in names:
        raise ValueError(f"camera {name!r} is invalid; allowed: {', '.join(names)}")
    return names.index(name)


def render_intrinsics(m: mujoco.MjModel, cam: int, width: int, height: int) -> np.ndarray:
    """OpenCV 3x3 intrinsics of camera `cam` rendered at width x height, as MJX-Warp's `compute_ray` casts the
    ray of pixel (px, py) through (px + 0.5) / W of the frustum's near-plane extent (fx != fy where the
    sensor's field, cropped to the image's aspect, is not of that aspect: a squashed camera)."""
    if width < 1 or height < 1:
        raise ValueError(f"resolution {width}x{height} is invalid; allowed: positive width and height")
    if int(m.cam_projection[cam]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
        raise ValueError(f"camera {m.camera(cam).name!r} is orthographic; allowed: a perspective camera")
    aspect = width / height
    sw, sh = (float(v) for v in m.cam_sensorsize[cam])
    if sh != 0.0:  # intrinsics given: focal (fx, fy) and principal offset (cx, cy) in sensor units
        fx, fy, cx, cy = (float(v) for v in m.cam_intrinsic[cam])
        if aspect > sw / sh:
            sh = sw / aspect
        elif aspect < sw / sh:
            sw = sh * aspect
        left, right = -(0.5 * sw - cx) / fx, (0.5 * sw + cx) / fx
        top, bottom = (0.5 * sh - cy) / fy, -(0.5 * sh + cy) / fy
    else:
        half_h = math.tan(math.radians(float(m.cam_fovy[cam])) / 2.0)
        left, right, top, bottom = -half_h * aspect, half_h * aspect, half_h, -half_h
    # x_near = left + (right - left) (u + 0.5) / W with x_near = X / -Z (MuJoCo axes) = X_cv / Z_cv; y flips.
    fpx, fpy = width / (right - left), height / (top - bottom)
    return np.array([[fpx, 0.0, -left * fpx - 0.5], [0.0, fpy, top * fpy - 0.5], [0.0, 0.0, 1.0]])


def stretch_sensor(m: mujoco.MjModel, cam: int, width: int, height: int) -> mujoco.MjModel:
    """A copy of `m` whose camera `cam` (with `sensorsize`) renders its whole field of view (the full sensor's
    frustum) into width x height: sensor width, focal x and principal x scaled to the image's aspect, so MuJoCo
    crops nothing. The render is the full-sensor image resized to width x height (square pixels where the
    field's tangents are in the image's aspect)."""
    if width < 1 or height < 1:
        raise ValueError(f"resolution {width}x{height} is invalid; allowed: positive width and height")
    sw, sh = (float(v) for v in m.cam_sensorsize[cam])
    if sh == 0.0 or int(m.cam_projection[cam]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
        raise ValueError(f"camera {m.camera(cam).name!r} has no sensorsize; allowed: a perspective camera with a "
                         "sensor (e.g. a squashed one)")
    out = copy.deepcopy(m)
    sx = (width / height) / (sw / sh)
    out.cam_sensorsize[cam, 0] = sw * sx
    out.cam_intrinsic[cam, 0] *= sx
    out.cam_intrinsic[cam, 2] *= sx
    return out


def table_top(m: mujoco.MjModel) -> float:
    """Height (m) of the top surface of the model's `table` geom (a plane, or a box's top face)."""
    try:
        g = m.geom("table").id
    except KeyError:
        raise ValueError("the model has no 'table' geom; allowed: a task declaring homography_plane_z") from None
    top = m.geom_pos[g][2] + (0.0 if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_PLANE) else m.geom_size[g][2])
    return float(top)


def _task_cls(task: str) -> type:
    from symmgrid_mjx.envs import registry  # registry imports the env, which imports this module's siblings

    return registry.get_task(task).task_cls


def plane_height(task: str, m: mujoco.MjModel | None = None) -> float:
    """The plane (m, base z) a task's fixed-camera warp is exact for: its Task's `homography_plane_z` class
    attribute where set (e.g. the tray base the object rests on), else the table top of its scene (`m`)."""
    cls = _task_cls(task)
    z = getattr(cls, "homography_plane_z", None)
    if z is not None:
        if not math.isfinite(float(z)):
            raise ValueError(f"homography_plane_z={z!r} of task {task!r} is invalid; allowed: a finite height in m")
        return float(z)
    return table_top(compile_task_scene(task) if m is None else m)


def compile_task_scene(task: str) -> mujoco.MjModel:
    from symmgrid_mjx.envs import assets

    cls = _task_cls(task)
    return assets.compile_scene(cls.scene, cls.tool)


@dataclasses.dataclass(frozen=True)
class CameraGeometry:
    """A fixed camera as rendered at `width` x `height`: OpenCV `intrinsics`, MuJoCo world pose (`xpos` (3,),
    `xmat` (3, 3), axes as columns, looking down -z) and the task's `plane_z`."""

    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    xpos: np.ndarray
    xmat: np.ndarray
    plane_z: float

    def opencv_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World->camera (R_wc, t_wc) in OpenCV's axes: X_cam = R_wc X_world + t_wc."""
        r_wc = (self.xmat @ _MJ_TO_CV).T
        return r_wc, -r_wc @ self.xpos

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """(n, 2) OpenCV pixels of world points (n, 3) through the pinhole (host, float64)."""
        r_wc, t_wc = self.opencv_pose()
        x = np.asarray(xyz, np.float64) @ r_wc.T + t_wc
        q = x @ self.intrinsics.T
        return q[:, :2] / q[:, 2:3]


def fixed_camera_geometry(task: str, camera: str, image_size: int, m: mujoco.MjModel | None = None) -> CameraGeometry:
    """`camera` of `task`'s scene (`m`: its compiled model, default compiled here) at image_size^2; one-line
    errors for a camera the model lacks, one that moves with a body or tracks one, and one that does not look
    down at the task's plane."""
    m = compile_task_scene(task) if m is None else m
    cam = camera_id(m, camera)
    if int(m.cam_bodyid[cam]) != 0 or int(m.cam_mode[cam]) != int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED):
        raise ValueError(f"camera {camera!r} moves with body {m.body(int(m.cam_bodyid[cam])).name!r} and has no fixed "
                         "plane homography; allowed: a camera fixed to the world (an egocentric one is not warped)")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    z = plane_height(task, m)
    xpos, xmat = np.array(d.cam_xpos[cam], np.float64), np.array(d.cam_xmat[cam], np.float64).reshape(3, 3)
    if xpos[2] <= z or -xmat[2, 2] >= 0.0:  # above the plane, optical axis (-z of the camera) pointing down
        raise ValueError(f"camera {camera!r} (at z={xpos[2]:.3f} m, optical axis z={-xmat[2, 2]:+.3f}) does not look "
                         f"down at the plane z={z:.3f} m of task {task!r}; allowed: a camera above it, looking down")
    k = render_intrinsics(m, cam, image_size, image_size)
    return CameraGeometry(camera, int(image_size), int(image_size), k, xpos, xmat, z)


def calibration_points(centre_xy: tuple[float, float], n_x: int = 5, n_y: int = 4,
                       half_extent: tuple[float, float] = (0.12, 0.2)) -> np.ndarray:
    """(n_x n_y, 2) grid of plane points (m, base frame) around `centre_xy` (the paper: 20 on the tray base)."""
    xs = centre_xy[0] + np.linspace(-half_extent[0], half_extent[0], n_x)
    ys = centre_xy[1] + np.linspace(-half_extent[1], half_extent[1], n_y)
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)


def render_marker_centroids(task: str, camera: str, points: np.ndarray, res: int,
                            radius: float = MARKER_RADIUS_M) -> np.ndarray:
    """(n, 2) OpenCV pixel centroids of a red disc of `radius` m lying on the task's plane at each of `points`
    (n, 2), rendered by MJX-Warp at res^2 with the robot at home; NaN where no marker pixel shows.
    One world per point, one render call (host; compiles a render program)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from symmgrid_mjx.envs import assets, render
    from symmgrid_mjx.robot import fr3

    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 1:
        raise ValueError(f"points of shape {points.shape} are invalid; allowed: (n, 2) plane xy in m")
    if not 0.0 < radius < 0.1:
        raise ValueError(f"radius={radius!r} is invalid; allowed: 0 < radius < 0.1 m")
    m = compile_task_scene(task)
    z = plane_height(task, m)
    # The env's own model with its table turned into the marker (the only red thing; every other geom as the
    # env renders it, the robot at home hiding what it hides); each world moves the marker to its point.
    m = copy.deepcopy(m)
    g = m.geom("table").id
    m.geom_type[g] = mujoco.mjtGeom.mjGEOM_CYLINDER
    m.geom_size[g] = (radius, _MARKER_HALF_HEIGHT_M, 0.0)
    m.geom_aabb[g] = (0.0, 0.0, 0.0, radius, radius, _MARKER_HALF_HEIGHT_M)
    m.geom_rbound[g] = math.hypot(radius, _MARKER_HALF_HEIGHT_M)
    m.geom_rgba[g] = (1.0, 0.0, 0.0, 1.0)
    m.geom_matid[g] = -1
    d = mujoco.MjData(m)
    d.qpos[assets.ModelIds.from_model(m).arm_qpos] = fr3.Q_HOME
    mujoco.mj_forward(m, d)
    n, dev = len(points), jax.local_devices()[0]
    cams = render.Cameras(m, mjx.put_model(m, impl="warp", device=dev), (camera,), res, n, d)
    d0 = mjx.put_data(m, d, impl="warp", device=dev)
    xyz = jnp.asarray(np.concatenate([points, np.full((n, 1), z)], 1), jnp.float32)
    if not np.allclose(d.geom_xmat[g], np.eye(3).ravel()):
        raise ValueError("the table geom is tilted; allowed: a horizontal table (its xmat the identity)")
    batched = jax.vmap(lambda p: d0.replace(geom_xpos=d0.geom_xpos.at[g].set(p)))(xyz)
    img = np.asarray(jax.jit(cams.render_all_geoms)(batched)[1][camera]).astype(np.int32)
    red = (img[..., 0] > 150) & (img[..., 1] < 60) & (img[..., 2] < 60)
    vv, uu = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64), indexing="ij")
    out = np.full((n, 2), np.nan)
    for i in np.flatnonzero(red.any((1, 2))):
        out[i] = uu[red[i]].mean(), vv[red[i]].mean()
    return out
