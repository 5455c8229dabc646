"""The simulated FR3's MuJoCo model: locating `assets/`, compiling a task scene with its held tool and its
squashed cameras, and the model indices every env and the fake robot cache once per compiled model
(`ModelIds`)."""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import warnings
from pathlib import Path

import mujoco
import numpy as np

from symmgrid_mjx.robot.fr3 import ARM_JOINTS, Q_HOME


def asset_dir() -> Path:
    """`assets/` from an installed wheel (symmgrid_mjx/assets) or from the checkout."""
    try:
        packaged = Path(str(importlib.resources.files("symmgrid_mjx.assets")))
        if (packaged / "fr3.xml").is_file():
            return packaged
    except ModuleNotFoundError:
        pass
    here = Path(__file__).resolve().parents[2] / "assets"
    if (here / "fr3.xml").is_file():
        return here
    raise FileNotFoundError(f"symmgrid_mjx assets not found (looked in the package and in {here})")


def _local_quat(el: mujoco.MjsGeom | mujoco.MjsBody | mujoco.MjsCamera) -> np.ndarray:
    """An element's orientation in its parent as a wxyz quat, from `quat` or `xyaxes` (what fr3.xml uses)."""
    kind = el.alt.type
    if kind == mujoco.mjtOrientation.mjORIENTATION_QUAT:
        return np.asarray(el.quat, np.float64)
    if kind != mujoco.mjtOrientation.mjORIENTATION_XYAXES:
        raise ValueError(f"gripper_yaw: hand element {el.name!r} has orientation {kind.name}; allowed: quat, xyaxes")
    x, y = np.asarray(el.alt.xyaxes[:3], np.float64), np.asarray(el.alt.xyaxes[3:], np.float64)
    x = x / np.linalg.norm(x)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.stack([x, y, np.cross(x, y)], 1).ravel())
    return q


def _edit_hand(spec: mujoco.MjSpec) -> None:
    """A scene's edits of the shared hand, declared in its `<custom>` (assets/object_relocation.xml): the numeric
    `gripper_yaw` (rad) turns everything on the hand (its housing, fingers, cameras) about the hand's z axis,
    which holds the flange and the TCP, so the TCP frame stays; the text `remove_cameras` (space-separated
    names) deletes cameras."""
    yaw = next((float(n.data[0]) for n in spec.numerics if n.name == "gripper_yaw"), 0.0)
    if yaw:
        hand = spec.body("fr3_hand")
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        q_yaw = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        for el in (*hand.geoms, *hand.bodies, *hand.cameras):
            el.pos = rot @ np.asarray(el.pos)
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, q_yaw, _local_quat(el))
            el.quat = q
            el.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    for t in spec.texts:
        if t.name == "remove_cameras":
            for name in t.data.split():
                spec.delete(spec.camera(name))


SQUASH_CAMERAS = "squash_cameras"  # custom text: cameras whose square image is a whole frame resized
SQUASH_ASPECT = "squash_aspect"  # custom numeric: that frame's width / height


def _squash_cameras(spec: mujoco.MjSpec) -> None:
    """A scene's squashed cameras, declared in its `<custom>` (assets/object_relocation.xml): each camera named
    in the text `squash_cameras` (a fovy camera) becomes a camera whose square render is its whole frame of
    width / height `squash_aspect` (vertical field fovy, horizontal tangent `squash_aspect` times wider) resized
    to the square, as SERL resizes an uncropped frame. MuJoCo (and MJX-Warp) crop a sensor to the image's
    aspect, so a 4:3 sensor would give the centred crop; the sensor is a unit square instead with
    focal = 0.5 / tan(half field) per axis (fx = fy / aspect): non-square pixels at a square render."""
    names = next((t.data.split() for t in spec.texts if t.name == SQUASH_CAMERAS), [])
    if not names:
        return
    aspect = next((float(n.data[0]) for n in spec.numerics if n.name == SQUASH_ASPECT), float("nan"))
    if not (math.isfinite(aspect) and 0.1 <= aspect <= 10.0):
        raise ValueError(f"{SQUASH_ASPECT}={aspect!r} is invalid; allowed: a frame width / height in [0.1, 10]")
    for name in names:
        cam = spec.camera(name)
        if cam is None:
            allowed = ", ".join(c.name for c in spec.cameras)
            raise ValueError(f"{SQUASH_CAMERAS} camera {name!r} is invalid; allowed: {allowed}")
        if cam.proj != mujoco.mjtProjection.mjPROJ_PERSPECTIVE or np.any(np.asarray(cam.sensor_size) != 0):
            raise ValueError(f"{SQUASH_CAMERAS} camera {name!r} is invalid; allowed: a perspective fovy camera "
                             "(no sensorsize)")
        tan_y = math.tan(math.radians(cam.fovy) / 2.0)
        cam.sensor_size = [1.0, 1.0]
        cam.focal_length = [0.5 / (aspect * tan_y), 0.5 / tan_y]
        cam.principal_length = [0.0, 0.0]


def squashed_cameras(m: mujoco.MjModel) -> tuple[str, ...]:
    """The cameras `compile_scene` squashed in `m` (its scene's custom text `squash_cameras`)."""
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXT, SQUASH_CAMERAS)
    if i < 0:
        return ()
    adr, size = int(m.text_adr[i]), int(m.text_size[i])
    return tuple(bytes(m.text_data[adr : adr + size]).rstrip(b"\0").decode().split())


def compile_scene(scene: str, tool: str | None = None) -> mujoco.MjModel:
    """Compile `assets/<scene>.xml` with the scene's hand edits (`_edit_hand`) and squashed cameras
    (`_squash_cameras`), attaching `assets/<tool>.xml`'s first body at the `tcp` site."""
    root = asset_dir()
    path = root / f"{scene}.xml"
    if not path.is_file():
        raise FileNotFoundError(f"scene {scene!r} not found at {path}")
    spec = mujoco.MjSpec.from_file(str(path))
    _edit_hand(spec)
    _squash_cameras(spec)
    if tool is not None:
        tspec = mujoco.MjSpec.from_file(str(root / f"{tool}.xml"))
        body = tspec.worldbody.first_body()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            spec.site("tcp").attach_body(body, "tool/", "")
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class ModelIds:
    """Indices cached as NumPy/ints once per compiled model."""

    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    finger_qpos: np.ndarray
    gripper_actuator: int
    tcp_site: int
    flange_site: int
    hand_body: int
    force_adr: int
    torque_adr: int
    hand_subtree_mass: float
    hand_subtree_com_local: np.ndarray  # in the flange (hand) frame, fingers closed

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> ModelIds:
        jnt = [m.joint(n) for n in ARM_JOINTS]
        fingers = [m.joint("fr3_finger_joint1"), m.joint("fr3_finger_joint2")]
        hand = m.body("fr3_hand").id
        d = mujoco.MjData(m)
        d.qpos[[int(j.qposadr[0]) for j in jnt]] = Q_HOME
        mujoco.mj_forward(m, d)
        com_local = d.xmat[hand].reshape(3, 3).T @ (d.subtree_com[hand] - d.xpos[hand])
        return cls(
            arm_qpos=np.array([int(j.qposadr[0]) for j in jnt]),
            arm_dof=np.array([int(j.dofadr[0]) for j in jnt]),
            finger_qpos=np.array([int(j.qposadr[0]) for j in fingers]),
            gripper_actuator=m.actuator("fr3_gripper").id,
            tcp_site=m.site("tcp").id,
            flange_site=m.site("flange").id,
            hand_body=hand,
            force_adr=int(m.sensor("flange_force").adr[0]),
            torque_adr=int(m.sensor("flange_torque").adr[0]),
            hand_subtree_mass=float(m.body_subtreemass[hand]),
            hand_subtree_com_local=com_local,
        )
