"""SERL's interface, shared by the simulation, the symmetry engine, the learner and the robot adapter.

Owns: the flattened observation layout, the per-task SERL parameters (target, reset, safety boxes,
action scale, cameras, controller parameter sets; presets "serl" and "fractalserl", JSON files via
`load_task_params`), the reset goal as SERL's reset commands it (`reset_pose6`, `serl_reset_quat`) and the
pose math of SERL's wrappers (RelativeFrame, Quat2Euler, the step's action-to-pose rule, the safety-box
and inner-box clips and the peg reward). Everything here is a pure function of arrays in ``jax.numpy``; it
works unjitted on NumPy input (the robot side) and inside jit/vmap (the simulation). Quaternions are xyzw,
Euler angles are SciPy's extrinsic ``"xyz"``: R = Rz @ Ry @ Rx. SERL citations are rail-berkeley/serl
cd5f7e7, serl_robot_infra/franka_env/ (envs/franka_env.py, envs/*/config.py, the task env classes,
utils/rotations.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import jax.numpy as jnp

from symmgrid_mjx.fileio import atomic_write
from symmgrid_mjx.robot import update_param

# Flattened `state` after SERL's FlattenObservation: keys sorted alphabetically.
STATE_FIELDS: tuple[tuple[str, int], ...] = (
    ("gripper_pose", 1),
    ("tcp_force", 3),
    ("tcp_pose", 6),
    ("tcp_torque", 3),
    ("tcp_vel", 6),
)
STATE_DIM = sum(n for _, n in STATE_FIELDS)


def _slices() -> dict[str, slice]:
    out, i = {}, 0
    for name, n in STATE_FIELDS:
        out[name] = slice(i, i + n)
        i += n
    return out


STATE_SLICES: Mapping[str, slice] = _slices()
TCP_X_INDEX = STATE_SLICES["tcp_pose"].start  # relative x of the TCP in `state`
TCP_Y_INDEX = TCP_X_INDEX + 1
EGOCENTRIC_PREFIX = "wrist"  # cameras on the arm; every other camera is fixed (exocentric)
DIRECTIONS = ("forward", "backward")  # the relocation's task_id 0 and 1 (tray 0 -> 1, and back)
REWARD_THRESHOLD: tuple[float, ...] = (0.01, 0.01, 0.01, 0.2, 0.2, 0.2)
CONTROL_HZ = 10.0
# The gripper the robot server reports (franka_server.py `--gripper_type`); its reading is `gripper_pose`.
GRIPPERS: tuple[str, ...] = ("franka", "robotiq")
ROBOTIQ_CLOSED = 255  # a Robotiq's gPO: 0 open .. 255 closed
FRANKA_MAX_WIDTH = 0.1  # m; franka_gripper_server.py `move`: "width in [0, 0.1]m"
RESET_GRIPPER: tuple[str, ...] = ("close", "open", "keep")
ANGLE_ERRORS: tuple[str, ...] = ("abs", "wrapped")
_CLIP_AXES = ("x", "y", "z", "neg_x", "neg_y", "neg_z")
# A SERL `/update_param` body (COMPLIANCE_PARAM / PRECISION_PARAM) as (name, value) pairs, SERL's key order.
ParamSet = tuple[tuple[str, float], ...]


def _param_set(tclip: tuple[float, ...], rclip: tuple[float, ...], stiffness: tuple[float, float] = (2000, 150),
               damping: tuple[float, float] = (89, 7), ki: tuple[float, float] = (0, 0)) -> ParamSet:
    """A SERL config dict in its key order (peg_env/config.py:50-69); clips are (x, y, z, neg_x, neg_y, neg_z)."""
    return (("translational_stiffness", stiffness[0]), ("translational_damping", damping[0]),
            ("rotational_stiffness", stiffness[1]), ("rotational_damping", damping[1]),
            ("translational_Ki", ki[0]),
            *((f"translational_clip_{a}", v) for a, v in zip(_CLIP_AXES, tclip, strict=True)),
            *((f"rotational_clip_{a}", v) for a, v in zip(_CLIP_AXES, rclip, strict=True)),
            ("rotational_Ki", ki[1]))


# rail-berkeley/serl cd5f7e7, serl_robot_infra/franka_env/envs/*/config.py COMPLIANCE_PARAM / PRECISION_PARAM.
PEG_COMPLIANCE_PARAM = _param_set((0.003, 0.003, 0.01) * 2, (0.02,) * 6)  # peg_env/config.py:50-69
CABLE_COMPLIANCE_PARAM = _param_set((0.005,) * 6, (0.05, 0.05, 0.02) * 2)  # cable_env/config.py:50-69
# bin_relocation_env/config.py:49-68
BIN_COMPLIANCE_PARAM = _param_set((0.006, 0.006, 0.005) * 2, (0.05, 0.05, 0.02) * 2)
# The same in all three: peg_env/config.py:70-89, cable_env/config.py:70-89, bin_relocation_env/config.py:69-88.
PRECISION_PARAM = _param_set((0.01,) * 6, (0.05,) * 6, stiffness=(3000, 300), damping=(89, 9), ki=(0.1, 0.1))


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_numbers(name: str, v: Any, sizes: tuple[int, ...]) -> None:
    if not isinstance(v, tuple) or len(v) not in sizes or not all(_finite(x) for x in v):
        n = " or ".join(str(s) for s in sizes)
        raise ValueError(f"{name}={v!r} is invalid; allowed: a tuple of {n} finite numbers")


def _check_param_set(name: str, v: Any) -> None:
    ok = isinstance(v, tuple) and v and all(isinstance(kv, tuple) and len(kv) == 2 for kv in v)
    if not ok:
        raise ValueError(f"{name}={v!r} is invalid; allowed: SERL /update_param (name, value) pairs")
    try:  # the robot's own names and ranges (robot/update_param.py), so a task file fails at load, not on the robot
        update_param.check_serl_params(dict(v))
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None


@dataclasses.dataclass(frozen=True)
class TaskParams:
    """One task's SERL configuration; poses are [x, y, z, rx, ry, rz] in the robot base frame, Euler angles
    as SERL's configs write them (see `serl_reset_quat` for what SERL's reset makes of them).

    Reset (SERL's FrankaEnv.reset / go_to_rest and the task's go_to_rest override): `reset_gripper` (None:
    "close" where `gripper_closed`, else "open"), a lift of `reset_lift` m, the move to `reset_pose6`'s goal.
    `reset_pose_override` (6) replaces SERL's `RESET_POSE = TARGET_POSE + [0, 0, reset_z_offset, 0, 0, 0]`
    (a recorded reset pose). Trays (relocation): `reset_y_offsets` / `reset_x_offsets` from the target, one
    per `task_id` (0 forward, 1 backward; None: a random tray each reset, not SERL's). `compliance_param` /
    `precision_param`: the task's `/update_param` bodies. `inner_box_*_offset` (3, from the target xyz): the
    relocation's inner safety box (`clip_inner_box`). `uncropped_cameras` are resized without SERL's square
    crop. `angle_error`: how the pose reward compares Euler angles ("abs": SERL's |euler|; "wrapped": the
    SymmGrid authors' fork's wrapped difference).
    """

    name: str
    target_pose: tuple[float, ...]
    random_xy: float
    random_rz: float
    action_scale: tuple[float, float, float]
    box_low_offset: tuple[float, ...]
    box_high_offset: tuple[float, ...]
    cameras: tuple[str, ...]
    gripper_closed: bool
    num_demos: int
    reset_z_offset: float = 0.1
    reset_y_offsets: tuple[float, ...] = ()  # relocation: forward/backward reset on either tray
    gripper_penalty: float = 0.0
    max_episode_steps: int = 100
    # What `gripper_pose` reads (`gripper_reading`); the FR3 twin carries the Franka hand.
    gripper: Literal["franka", "robotiq"] = "franka"
    compliance_param: ParamSet = PEG_COMPLIANCE_PARAM
    precision_param: ParamSet = PRECISION_PARAM
    reset_lift: float = 0.1  # franka_peg_insert.py:29 `reset_pose[2] += 0.10`
    reset_gripper: Literal["close", "open", "keep"] | None = None
    reset_x_offsets: tuple[float, ...] = ()
    task_id: int | None = 0  # franka_bin_relocation.py:23 `self.task_id = 0`
    reset_pose_override: tuple[float, ...] = ()
    inner_box_low_offset: tuple[float, ...] = ()
    inner_box_high_offset: tuple[float, ...] = ()
    uncropped_cameras: tuple[str, ...] = ()
    angle_error: Literal["abs", "wrapped"] = "abs"

    def __post_init__(self) -> None:
        if self.gripper not in GRIPPERS:
            raise ValueError(f"gripper={self.gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")
        for name, sizes in (("target_pose", (6,)), ("box_low_offset", (6,)), ("box_high_offset", (6,)),
                            ("action_scale", (3,)), ("reset_pose_override", (0, 6)),
                            ("inner_box_low_offset", (0, 3)), ("inner_box_high_offset", (0, 3))):
            _check_numbers(name, getattr(self, name), sizes)
        for name in ("reset_y_offsets", "reset_x_offsets"):
            v = getattr(self, name)
            _check_numbers(name, v, (len(v),) if isinstance(v, tuple) else (0,))
        for name in ("random_xy", "random_rz", "reset_z_offset", "gripper_penalty", "reset_lift"):
            if not _finite(getattr(self, name)):
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid; allowed: a finite number")
        _check_param_set("compliance_param", self.compliance_param)
        _check_param_set("precision_param", self.precision_param)
        if len(self.inner_box_low_offset) != len(self.inner_box_high_offset):
            raise ValueError(f"inner_box_low_offset={self.inner_box_low_offset!r} is invalid; allowed: as many "
                             f"values (0 or 3) as inner_box_high_offset={self.inner_box_high_offset!r}")
        if self.reset_x_offsets and self.reset_y_offsets and len(self.reset_x_offsets) != len(self.reset_y_offsets):
            raise ValueError(f"reset_x_offsets={self.reset_x_offsets!r} is invalid; allowed: one per tray, as "
                             f"reset_y_offsets={self.reset_y_offsets!r}")
        if self.task_id is not None:
            trays = max(self.num_trays, 1)
            if isinstance(self.task_id, bool) or not isinstance(self.task_id, int) or not 0 <= self.task_id < trays:
                raise ValueError(f"task_id={self.task_id!r} is invalid; allowed: None or 0..{trays - 1}")
        if self.reset_gripper not in (None, *RESET_GRIPPER):
            allowed = ", ".join(RESET_GRIPPER)
            raise ValueError(f"reset_gripper={self.reset_gripper!r} is invalid; allowed: None, {allowed}")
        if self.angle_error not in ANGLE_ERRORS:
            raise ValueError(f"angle_error={self.angle_error!r} is invalid; allowed: {', '.join(ANGLE_ERRORS)}")
        bad = [c for c in self.uncropped_cameras if c not in self.cameras]
        if bad:
            raise ValueError(f"uncropped_cameras={self.uncropped_cameras!r} is invalid; allowed: cameras of the task "
                             f"({', '.join(self.cameras)})")

    @property
    def action_dim(self) -> int:
        return 6 if self.gripper_closed else 7

    @property
    def num_trays(self) -> int:
        """Reset trays (`task_id` values); 0 for a task without them."""
        return max(len(self.reset_y_offsets), len(self.reset_x_offsets))

    @property
    def base_reset_pose(self) -> tuple[float, ...]:
        """SERL's RESET_POSE (`reset_pose_override`, else target + `reset_z_offset` in z), before any tray."""
        if self.reset_pose_override:
            return tuple(self.reset_pose_override)
        p = list(self.target_pose)
        p[2] += self.reset_z_offset
        return tuple(p)

    def tray_reset_pose(self, tray: int) -> tuple[float, ...]:
        """`base_reset_pose` with x / y set on tray `tray` as FrankaBinRelocation.reset does
        (franka_bin_relocation.py:129-134: `resetpos[1] = TARGET_POSE[1] +- 0.1`); unchanged without trays."""
        p = list(self.base_reset_pose)
        if self.reset_y_offsets:
            p[1] = self.target_pose[1] + self.reset_y_offsets[tray]
        if self.reset_x_offsets:
            p[0] = self.target_pose[0] + self.reset_x_offsets[tray]
        return tuple(p)

    @property
    def reset_pose(self) -> tuple[float, ...]:
        """The nominal reset pose: `tray_reset_pose(task_id)` (tray 0 when `task_id` is None)."""
        return self.tray_reset_pose(self.task_id or 0)

    @property
    def random_reset(self) -> bool:
        """SERL's RANDOM_RESET: a task with a random range (the relocation has none: RANDOM_RESET = False)."""
        return self.random_xy > 0 or self.random_rz > 0

    @property
    def reset_gripper_cmd(self) -> int:
        """The reset's binary gripper command: -1 close (peg, cable: franka_peg_insert.py:21), +1 open (bin:
        franka_bin_relocation.py:143), 0 none."""
        mode = self.reset_gripper or ("close" if self.gripper_closed else "open")
        return {"close": -1, "open": 1, "keep": 0}[mode]

    @property
    def box_low(self) -> tuple[float, ...]:
        return tuple(t + o for t, o in zip(self.target_pose, self.box_low_offset, strict=True))

    @property
    def box_high(self) -> tuple[float, ...]:
        return tuple(t + o for t, o in zip(self.target_pose, self.box_high_offset, strict=True))

    @property
    def egocentric_cameras(self) -> tuple[str, ...]:
        return tuple(c for c in self.cameras if c.startswith(EGOCENTRIC_PREFIX))

    @property
    def exocentric_cameras(self) -> tuple[str, ...]:
        return tuple(c for c in self.cameras if not c.startswith(EGOCENTRIC_PREFIX))


_PI6 = math.pi / 6
PEG_INSERT = TaskParams(
    name="peg_insert",
    target_pose=(0.5906, 0.0777, 0.0938, 3.1100, 0.0147, -0.0079),
    random_xy=0.05,
    random_rz=_PI6,
    action_scale=(0.02, 0.1, 1.0),
    box_low_offset=(-0.05, -0.05, 0.0, -0.01, -0.01, -_PI6),
    box_high_offset=(0.05, 0.05, 0.1, 0.01, 0.01, _PI6),
    cameras=("wrist_1", "wrist_2"),
    gripper_closed=True,
    num_demos=20,
)
CABLE_ROUTE = TaskParams(
    name="cable_route",
    target_pose=(0.4606, -0.0244, 0.0263, 3.1331, 0.0182, 1.5825),
    random_xy=0.1,
    random_rz=_PI6,
    action_scale=(0.05, 0.3, 1.0),
    box_low_offset=(-0.1, -0.1, -0.001, -0.01, -0.01, -_PI6),
    box_high_offset=(0.1, 0.1, 0.1, 0.01, 0.01, _PI6),
    cameras=("wrist_1", "wrist_2"),
    gripper_closed=True,
    num_demos=20,
    compliance_param=CABLE_COMPLIANCE_PARAM,
    reset_lift=0.05,  # franka_cable_route.py:30
)
OBJECT_RELOCATION = TaskParams(
    name="object_relocation",
    target_pose=(0.485, 0.025, 0.0476, 3.1331, 0.0182, 1.5825),
    random_xy=0.0,  # bin_relocation_env/config.py:26 RANDOM_RESET = False
    random_rz=0.0,
    action_scale=(0.05, 0.1, 1.0),
    box_low_offset=(-0.07, -0.15, -0.001, -0.01, -0.01, -_PI6),
    box_high_offset=(0.07, 0.15, 0.1, 0.01, 0.01, _PI6),
    cameras=("wrist_1", "front"),
    gripper_closed=False,
    num_demos=30,
    reset_y_offsets=(0.1, -0.1),  # franka_bin_relocation.py:129-134: task_id 0 target y + 0.1, 1 - 0.1
    gripper_penalty=0.1,  # franka_env.py:63-64 (DefaultEnvConfig: APPLY_GRIPPER_PENALTY, 0.1)
    compliance_param=BIN_COMPLIANCE_PARAM,
    reset_lift=0.05,  # franka_bin_relocation.py:151
    inner_box_low_offset=(-0.07, -0.03, -0.001),  # franka_bin_relocation.py:30-34
    inner_box_high_offset=(0.07, 0.03, 0.04),
    uncropped_cameras=("front",),  # franka_bin_relocation.py:82-88: the front image is not cropped
)
TASK_PARAMS: Mapping[str, TaskParams] = {
    t.name: t for t in (PEG_INSERT, CABLE_ROUTE, OBJECT_RELOCATION)
}
# Not SERL's: a simplified reach on the peg scene (fixed reset, state-only learnable) for smoke tests.
PEG_REACH = dataclasses.replace(PEG_INSERT, name="peg_reach", random_xy=0.02, random_rz=0.0, num_demos=4,
                                max_episode_steps=30)
VARIANT_PARAMS: Mapping[str, TaskParams] = {PEG_REACH.name: PEG_REACH}

# The SymmGrid authors' FR3 values: lippyRobotics/fractalserl 9f96123, serl_robot_infra/franka_env/envs/.
# Their reward compares Euler angles wrapped (franka_env.py `compute_reward`, `angle_diff`): their peg target
# has rx = -3.128, which SERL's |euler| rule could never reach.
FRACTALSERL_PEG_INSERT = dataclasses.replace(
    PEG_INSERT,  # peg_env/config.py:13-15; the rest as SERL's; compliance x clips 0.008 (config.py:49, 52)
    target_pose=(0.6140227114814025, -0.08283620130379565, 0.07813127975429472, -3.128427831028935,
                 -0.03985221222452284, 1.5944114064687414),
    compliance_param=_param_set((0.008, 0.003, 0.01) * 2, (0.02,) * 6),
    angle_error="wrapped",
)
FRACTALSERL_CABLE_ROUTE = dataclasses.replace(
    CABLE_ROUTE,  # cable_env/config.py:13-20
    target_pose=(0.5712090556314777, 0.08195494837073188, -0.027075318869685436, 3.1256426554697843,
                 -0.0539225368305436, 1.6104289490096944),
    reset_gripper="keep",  # franka_cable_route.py:22: their reset's gripper command is commented out
    angle_error="wrapped",
)
FRACTALSERL_OBJECT_RELOCATION = dataclasses.replace(
    OBJECT_RELOCATION,  # bin_relocation_env/config.py:13-50
    target_pose=(0.575, 0.0, 0.0, 3.14, 0.0, 0.015),
    action_scale=(0.1, 0.2, 1.0),
    box_low_offset=(-0.13, -0.17, 0.0065, -0.01, -0.01, -_PI6),  # z: `TARGET_POSE[2] - (-0.0065)`
    box_high_offset=(0.13, 0.17, 0.1, 0.01, 0.01, _PI6),
    gripper_penalty=0.05,  # franka_env.py:64 GRIPPER_PENALTY = 0.05
    compliance_param=_param_set((0.006, 0.006, 0.008, 0.006, 0.006, 0.005), (0.05, 0.05, 0.02) * 2),
    # franka_bin_relocation.py:138-148: forward (x -0.025, y +0.025), backward (x -0.05, y -0.2).
    reset_x_offsets=(-0.025, -0.05),
    reset_y_offsets=(0.025, -0.2),
    inner_box_low_offset=(),  # franka_bin_relocation.py:30-34: a zero-size box at the target (none)
    inner_box_high_offset=(),
    angle_error="wrapped",
)
DEFAULT_PRESET = "serl"
TASK_PRESETS: Mapping[str, Mapping[str, TaskParams]] = {
    "serl": TASK_PARAMS,
    "fractalserl": {t.name: t for t in (FRACTALSERL_PEG_INSERT, FRACTALSERL_CABLE_ROUTE,
                                        FRACTALSERL_OBJECT_RELOCATION)},
}


def get_task_params(name: str, preset: str = DEFAULT_PRESET) -> TaskParams:
    """A task's parameters from a named preset: "serl" (rail-berkeley/serl's configs; the default for every
    task, and the only one with the variants) or "fractalserl" (the SymmGrid authors' FR3 values)."""
    if preset not in TASK_PRESETS:
        raise ValueError(f"unknown task-params preset {preset!r}; allowed: {', '.join(TASK_PRESETS)}")
    known = {**TASK_PRESETS[preset], **(VARIANT_PARAMS if preset == DEFAULT_PRESET else {})}
    if name not in known:
        raise ValueError(f"unknown task {name!r}; allowed: {', '.join(sorted(known))}")
    return known[name]


# ----------------------------------------------------------------------------------------------
# Task parameters as JSON: a user's own recorded target and reset poses, on top of a preset.

_JSON_STR_TUPLES = ("cameras", "uncropped_cameras")
_JSON_PARAM_SETS = ("compliance_param", "precision_param")
_JSON_ALIASES = {"reset_pose": "reset_pose_override"}
_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(TaskParams))


def task_params_to_json(p: TaskParams, preset: str | None = None) -> dict[str, Any]:
    """`p` as the JSON object `load_task_params` reads (every field; parameter sets as objects)."""
    out: dict[str, Any] = {} if preset is None else {"preset": preset}
    for name in _FIELD_NAMES:
        v = getattr(p, name)
        if name in _JSON_PARAM_SETS:
            v = dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[name] = v
    return out


def save_task_params(p: TaskParams, path: str | os.PathLike) -> Path:
    """Write `p` as JSON (atomically); `load_task_params(path)` gives `p` back."""
    text = json.dumps(task_params_to_json(p), indent=1, allow_nan=False) + "\n"
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _from_json(name: str, v: Any, base: TaskParams) -> Any:
    """A JSON value as the field `name` holds it (lists as tuples; a parameter-set object merged into
    `base`'s set, as (name, value) pairs)."""
    if name in _JSON_PARAM_SETS:
        if not isinstance(v, dict):
            raise ValueError(f"{name}={v!r} is invalid; allowed: an object of SERL /update_param names and numbers")
        return tuple({**dict(getattr(base, name)), **v}.items())
    if isinstance(v, list):
        if name in _JSON_STR_TUPLES and not all(isinstance(x, str) for x in v):
            raise ValueError(f"{name}={v!r} is invalid; allowed: a list of camera names")
        return tuple(v)
    default = next(f.default for f in dataclasses.fields(TaskParams) if f.name == name)
    if isinstance(default, tuple) or name in ("target_pose", "action_scale", "box_low_offset",
                                                "box_high_offset", "cameras"):
        raise ValueError(f"{name}={v!r} is invalid; allowed: a list")
    kinds = {"gripper_closed": bool, "num_demos": int, "max_episode_steps": int}
    want = kinds.get(name)
    if want is not None and (not isinstance(v, want) or (want is int and isinstance(v, bool))):
        raise ValueError(f"{name}={v!r} is invalid; allowed: {'true, false' if want is bool else 'an integer'}")
    if want is int and v < 1:
        raise ValueError(f"{name}={v!r} is invalid; allowed: a positive integer")
    return v


def load_task_params(path: str | os.PathLike) -> TaskParams:
    """Task parameters from a JSON file: {"name": TASK, "preset": "serl" | "fractalserl" (default "serl"),
    FIELD: VALUE, ...}, any `TaskParams` field overriding the preset's (lists for tuples; an object for
    `compliance_param` / `precision_param`, merged into the preset's; "reset_pose" is `reset_pose_override`).
    E.g. a recorded target and reset pose: {"name": "peg_insert", "target_pose": [...6], "reset_pose":
    [...6]}. What `save_task_params` writes loads back equal. The default preset of every task is "serl"
    (SERL's own values); "fractalserl" has the SymmGrid authors' FR3 values. A bad file: ValueError, one
    line, naming the file."""
    where = f"task params file {str(path)!r}"
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ValueError(f"cannot read {where}: {e.strerror or e}") from None
    try:
        obj = json.loads(text, parse_constant=_bad_constant)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: top level is {type(obj).__name__}; allowed: a JSON object with \"name\"")
    obj = {_JSON_ALIASES.get(k, k): v for k, v in obj.items()}
    preset = obj.pop("preset", DEFAULT_PRESET)
    name = obj.get("name")
    if not isinstance(name, str) or not isinstance(preset, str):
        raise ValueError(f"{where}: name={name!r}, preset={preset!r}; allowed: strings (a task and a preset)")
    try:
        base = get_task_params(name, preset)
        unknown = [k for k in obj if k not in _FIELD_NAMES]
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; allowed: preset, reset_pose, {', '.join(_FIELD_NAMES)}")
        return dataclasses.replace(base, **{k: _from_json(k, v, base) for k, v in obj.items()})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {str(e).splitlines()[0]}") from None


def _bad_constant(c: str) -> Any:
    raise ValueError(f"non-finite number {c}; allowed: finite numbers")


def gripper_reading(finger_sum: Any, gripper: str, max_width: float) -> jnp.ndarray:
    """`gripper_pose` as a SERL server with `gripper` reports it, from the fingers' summed opening (m).

    "franka": the finger-position sum in metres, as is (franka_gripper_server.py `_update_gripper`:
    `self.gripper_pos = np.sum(msg.position)` of /franka_gripper/joint_states). "robotiq": the raw `gPO`
    (robotiq_gripper_server.py `_update_gripper`: `self.gripper_pos = msg.gPO`, 0 open .. 255 closed as
    `rPR` in `_generate_gripper_command`), an integer, mapped linearly from `max_width` (fully open, 0) to
    closed (255). SERL's FrankaEnv puts either into the observation unscaled (franka_env.py `_update_currpos`).
    """
    s = jnp.asarray(finger_sum, jnp.float32)
    if gripper == "franka":
        return s
    if gripper == "robotiq":
        return jnp.clip(jnp.round(ROBOTIQ_CLOSED * (1.0 - s / max_width)), 0, ROBOTIQ_CLOSED)
    raise ValueError(f"gripper={gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")


def gripper_command_width(pos: int, gripper: str, max_width: float) -> float:
    """The summed finger opening (m) `/move_gripper` with `pos` (0..255, clipped) asks of `gripper`.

    "franka": franka_gripper_server.py `move`: `width = position / (255 * 10)` (255 is 0.1 m open),
    capped at `max_width`; "robotiq": `rPR = position` (0 open .. 255 closed), the inverse of
    `gripper_reading`'s map.
    """
    p = max(0, min(ROBOTIQ_CLOSED, int(pos)))
    if gripper == "franka":
        return min(p / (ROBOTIQ_CLOSED * 10), max_width)
    if gripper == "robotiq":
        return max_width * (1.0 - p / ROBOTIQ_CLOSED)
    raise ValueError(f"gripper={gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")


def check_gripper_reading(value: float, gripper: str) -> None:
    """ValueError (one line) if a server's gripper reading cannot come from `gripper` (a Robotiq's
    0..255 read as Franka metres, or a negative or over-range value)."""
    if gripper not in GRIPPERS:
        raise ValueError(f"gripper={gripper!r} is invalid; allowed: {', '.join(GRIPPERS)}")
    hi = FRANKA_MAX_WIDTH if gripper == "franka" else float(ROBOTIQ_CLOSED)
    if not 0.0 <= value <= hi:
        unit = "m (finger-position sum)" if gripper == "franka" else "(Robotiq gPO)"
        raise ValueError(f"gripper reading {value!r} is outside the {gripper} gripper's range 0..{hi:g} {unit}; "
                         f"allowed grippers: {', '.join(GRIPPERS)} (TaskParams.gripper)")


# ----------------------------------------------------------------------------------------------
# Rotation helpers (jnp; batched over leading axes where noted).


def quat_xyzw_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    q = jnp.asarray(q)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def mat_to_quat_xyzw(m: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix to a unit quaternion (xyzw, w >= 0), branch-free for jit."""
    m = jnp.asarray(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate solutions; pick the numerically largest pivot.
    cands = jnp.stack(
        [
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                       m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1),
            jnp.stack([1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                       m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
            jnp.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                       m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            jnp.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                       1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]], -1),
        ],
        -2,
    )
    piv = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    idx = jnp.argmax(piv, axis=-1)
    q = jnp.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., 3:4] < 0, -1.0, 1.0)


def euler_xyz_to_mat(e: jnp.ndarray) -> jnp.ndarray:
    """SciPy's extrinsic "xyz": rotate about base x, then base y, then base z."""
    e = jnp.asarray(e)
    cx, cy, cz = jnp.cos(e[..., 0]), jnp.cos(e[..., 1]), jnp.cos(e[..., 2])
    sx, sy, sz = jnp.sin(e[..., 0]), jnp.sin(e[..., 1]), jnp.sin(e[..., 2])
    return jnp.stack(
        [
            jnp.stack([cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz], -1),
            jnp.stack([cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz], -1),
            jnp.stack([-sy, sx * cy, cx * cy], -1),
        ],
        -2,
    )


def mat_to_euler_xyz(m: jnp.ndarray) -> jnp.ndarray:
    m = jnp.asarray(m)
    ry = jnp.arcsin(jnp.clip(-m[..., 2, 0], -1.0, 1.0))
    rx = jnp.arctan2(m[..., 2, 1], m[..., 2, 2])
    rz = jnp.arctan2(m[..., 1, 0], m[..., 0, 0])
    return jnp.stack([rx, ry, rz], -1)


def quat_to_euler_xyz(q: jnp.ndarray) -> jnp.ndarray:
    return mat_to_euler_xyz(quat_xyzw_to_mat(q))


def euler_xyz_to_quat(e: jnp.ndarray) -> jnp.ndarray:
    return mat_to_quat_xyzw(euler_xyz_to_mat(e))


def quat_wxyz_to_xyzw(q: jnp.ndarray) -> jnp.ndarray:
    """MuJoCo's wxyz to SERL's xyzw."""
    return jnp.concatenate([q[..., 1:], q[..., :1]], -1)


def pose6_to_pose7(pose6: jnp.ndarray) -> jnp.ndarray:
    pose6 = jnp.asarray(pose6)
    return jnp.concatenate([pose6[..., :3], euler_xyz_to_quat(pose6[..., 3:6])], -1)


# ----------------------------------------------------------------------------------------------
# SERL's reset goal and the orientation its `euler_2_quat` gives it.


def reset_pose6(task: TaskParams, tray: Any = None, dxy: Any = None, drz: Any = None) -> jnp.ndarray:
    """(6,) SERL's reset goal [x, y, z, rx, ry, rz] as its configs write it (before `euler_2_quat`).

    FrankaEnv.go_to_rest (franka_env.py:303-317): without randomisation (`dxy` None) the reset pose on tray
    `tray` (default `task.task_id`, 0 when None; may be traced); randomised, that pose's xy + `dxy` (2,) with
    the *target's* Euler angles and rz + `drz` (SERL takes them from TARGET_POSE, l.309-313).
    """
    trays = jnp.asarray([task.tray_reset_pose(k) for k in range(max(task.num_trays, 1))], jnp.float32)
    pose = trays[(task.task_id or 0) if tray is None else tray]
    if dxy is None:
        return pose
    euler = jnp.asarray(task.target_pose[3:], jnp.float32).at[2].add(drz)
    return jnp.concatenate([pose[:2] + jnp.asarray(dxy, jnp.float32), pose[2:3], euler])


def serl_reset_quat(euler: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) the quaternion SERL's reset sends for config Euler angles `euler` (utils/rotations.py:11-36
    `euler_2_quat`), kept as the real robot gets it: R = Rz(pi - rx) Ry(ry) Rx(rz), converted by
    pyquaternion's `Quaternion(matrix=R)` (its trace method, sign included) whose `.elements` are (w, x, y, z),
    then used as xyzw as they stand (franka_env.py:87-89, 313). Read as xyzw (SciPy, the robot server) that is
    the rotation `from_euler("xyz", (rx, -ry, rz))`: ry's sign flips (`serl_reset_euler`), rx and rz are kept.
    """
    e = jnp.asarray(euler)
    r = euler_xyz_to_mat(jnp.stack([e[..., 2], e[..., 1], jnp.pi - e[..., 0]], -1))  # Rz(yaw) Ry(pitch) Rx(roll)
    m = jnp.swapaxes(r, -1, -2)  # pyquaternion works on the transpose
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]

    def cand(t: jnp.ndarray, *rest: jnp.ndarray, at: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        q = list(rest)
        q.insert(at, t)
        return t, jnp.stack(q, -1)

    t_x, q_x = cand(1 + m00 - m11 - m22, m[..., 1, 2] - m[..., 2, 1], m[..., 0, 1] + m[..., 1, 0],
                    m[..., 2, 0] + m[..., 0, 2], at=1)
    t_y, q_y = cand(1 - m00 + m11 - m22, m[..., 2, 0] - m[..., 0, 2], m[..., 0, 1] + m[..., 1, 0],
                    m[..., 1, 2] + m[..., 2, 1], at=2)
    t_z, q_z = cand(1 - m00 - m11 + m22, m[..., 0, 1] - m[..., 1, 0], m[..., 2, 0] + m[..., 0, 2],
                    m[..., 1, 2] + m[..., 2, 1], at=3)
    t_w, q_w = cand(1 + m00 + m11 + m22, m[..., 1, 2] - m[..., 2, 1], m[..., 2, 0] - m[..., 0, 2],
                    m[..., 0, 1] - m[..., 1, 0], at=0)
    low_z = (m22 < 0)[..., None]
    q = jnp.where(low_z, jnp.where((m00 > m11)[..., None], q_x, q_y),
                  jnp.where((m00 < -m11)[..., None], q_z, q_w))
    t = jnp.where(low_z[..., 0], jnp.where(m00 > m11, t_x, t_y), jnp.where(m00 < -m11, t_z, t_w))
    return q * (0.5 / jnp.sqrt(jnp.maximum(t, 1e-12)))[..., None]


def serl_reset_euler(euler: jnp.ndarray) -> jnp.ndarray:
    """SciPy's "xyz" Euler angles of `serl_reset_quat(euler)`: (rx, -ry, rz)."""
    e = jnp.asarray(euler)
    return e * jnp.asarray([1.0, -1.0, 1.0], e.dtype)


def serl_reset_pose7(pose6: jnp.ndarray) -> jnp.ndarray:
    """The `/pose` SERL's reset moves to for a config-convention `pose6` (xyz, `serl_reset_quat`)."""
    pose6 = jnp.asarray(pose6)
    return jnp.concatenate([pose6[..., :3], serl_reset_quat(pose6[..., 3:6])], -1)


def serl_reset_pose6(pose6: jnp.ndarray) -> jnp.ndarray:
    """`pose6` with the Euler angles of the orientation SERL's reset commands (`serl_reset_euler`), so that
    `pose6_to_pose7` of it is `serl_reset_pose7(pose6)`'s rotation (the simulation's reset)."""
    pose6 = jnp.asarray(pose6)
    return jnp.concatenate([pose6[..., :3], serl_reset_euler(pose6[..., 3:6])], -1)


def skew(v: jnp.ndarray) -> jnp.ndarray:
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -v[..., 2], v[..., 1]], -1),
            jnp.stack([v[..., 2], z, -v[..., 0]], -1),
            jnp.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def serl_adjoint(pose7: jnp.ndarray) -> jnp.ndarray:
    """SERL's `construct_adjoint_matrix`: [[R, 0], [skew(p) R, R]] (its block placement, kept as is)."""
    pose7 = jnp.asarray(pose7)
    rot = quat_xyzw_to_mat(pose7[..., 3:7])
    zeros = jnp.zeros_like(rot)
    top = jnp.concatenate([rot, zeros], -1)
    bottom = jnp.concatenate([skew(pose7[..., :3]) @ rot, rot], -1)
    return jnp.concatenate([top, bottom], -2)


def serl_adjoint_inv(pose7: jnp.ndarray) -> jnp.ndarray:
    """Closed-form inverse of `serl_adjoint`: [[R^T, 0], [-R^T skew(p), R^T]]."""
    pose7 = jnp.asarray(pose7)
    rt = jnp.swapaxes(quat_xyzw_to_mat(pose7[..., 3:7]), -1, -2)
    zeros = jnp.zeros_like(rt)
    top = jnp.concatenate([rt, zeros], -1)
    bottom = jnp.concatenate([-rt @ skew(pose7[..., :3]), rt], -1)
    return jnp.concatenate([top, bottom], -2)


# ----------------------------------------------------------------------------------------------
# The wrapper stack: GripperClose -> RelativeFrame -> Quat2Euler -> Flatten.


def relative_pose6(tcp_pose7: jnp.ndarray, reset_pose7: jnp.ndarray) -> jnp.ndarray:
    """RelativeFrame + Quat2Euler: inv(T_reset) @ T as xyz + euler "xyz".

    SERL inverts the 4x4 with `np.linalg.inv`; here the rigid inverse [R^T, -R^T p] (the same
    transform, and no LU solve on the device).
    """
    reset_pose7, tcp_pose7 = jnp.asarray(reset_pose7), jnp.asarray(tcp_pose7)
    rt = jnp.swapaxes(quat_xyzw_to_mat(reset_pose7[..., 3:7]), -1, -2)
    pos = (rt @ (tcp_pose7[..., :3] - reset_pose7[..., :3])[..., None])[..., 0]
    rot = rt @ quat_xyzw_to_mat(tcp_pose7[..., 3:7])
    return jnp.concatenate([pos, mat_to_euler_xyz(rot)], -1)


def flat_state(
    tcp_pose7: jnp.ndarray,
    tcp_vel6: jnp.ndarray,
    tcp_force: jnp.ndarray,
    tcp_torque: jnp.ndarray,
    gripper_pose: jnp.ndarray,
    reset_pose7: jnp.ndarray,
) -> jnp.ndarray:
    """The (19,) `state` the policy sees, from base-frame robot readings (as /getstate gives them)."""
    vel = (serl_adjoint_inv(tcp_pose7) @ jnp.asarray(tcp_vel6)[..., None])[..., 0]
    parts = {
        "gripper_pose": jnp.reshape(jnp.asarray(gripper_pose), jnp.shape(tcp_force)[:-1] + (1,)),
        "tcp_force": jnp.asarray(tcp_force),
        "tcp_pose": relative_pose6(tcp_pose7, reset_pose7),
        "tcp_torque": jnp.asarray(tcp_torque),
        "tcp_vel": vel,
    }
    return jnp.concatenate([parts[k].astype(jnp.float32) for k, _ in STATE_FIELDS], -1)


def clip_safety_box(pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """SERL's `clip_safety_box`: xyz clipped; |rx| clipped with its sign restored; ry, rz clipped."""
    low, high = jnp.asarray(task.box_low), jnp.asarray(task.box_high)
    xyz = jnp.clip(pose7[..., :3], low[:3], high[:3])
    e = quat_to_euler_xyz(pose7[..., 3:7])
    sign = jnp.sign(e[..., 0])
    rx = sign * jnp.clip(jnp.abs(e[..., 0]), low[3], high[3])
    ryz = jnp.clip(e[..., 1:], low[4:], high[4:])
    return jnp.concatenate([xyz, euler_xyz_to_quat(jnp.concatenate([rx[..., None], ryz], -1))], -1)


def clip_inner_box(xyz: jnp.ndarray, cur_xyz: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """FrankaBinRelocation's inner safety box (franka_bin_relocation.py:24-34, 68-80): a commanded position
    `xyz` inside the box (bounds included, gym's `Box.contains`) is replaced by where the segment from the
    current position `cur_xyz` first enters it (`intersect_line_bbox`, l.36-66: the slab method on t in
    [0, 1], axes that do not move skipped); from inside the box that is `cur_xyz` itself. Outside: unchanged.
    The box is target xyz + `inner_box_low_offset` .. + `inner_box_high_offset`; none: `xyz` as is."""
    xyz, cur = jnp.asarray(xyz), jnp.asarray(cur_xyz)
    if not task.inner_box_low_offset:
        return xyz
    t = jnp.asarray(task.target_pose[:3], xyz.dtype)
    lo = t + jnp.asarray(task.inner_box_low_offset, xyz.dtype)
    hi = t + jnp.asarray(task.inner_box_high_offset, xyz.dtype)
    inside = jnp.all((xyz >= lo) & (xyz <= hi), -1, keepdims=True)
    d = xyz - cur
    moving = jnp.abs(d) > 1e-10
    safe = jnp.where(moving, d, 1.0)
    t_near = jnp.where(moving, jnp.minimum((lo - cur) / safe, (hi - cur) / safe), -jnp.inf)
    t_min = jnp.maximum(0.0, jnp.max(t_near, -1, keepdims=True))
    return jnp.where(inside, cur + t_min * d, xyz)


def commanded_pose(action: jnp.ndarray, tcp_pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """The pose sent with `/pose` for a policy action (in the EE frame, through RelativeFrame).

    GripperClose pads a 6-D action; RelativeFrame maps its 6 motion dims to the base frame with the
    adjoint of the current pose; FrankaEnv.step clips to [-1, 1], adds `a[:3] * scale[0]` to xyz, and
    left-multiplies `euler(a[3:6] * scale[1])` onto the current rotation; the result is box-clipped, and
    for a task with an inner box (relocation) `clip_inner_box`-ed from the current position.
    """
    a6 = jnp.asarray(action)[..., :6]
    a6 = (serl_adjoint(tcp_pose7) @ a6[..., None])[..., 0]
    a6 = jnp.clip(a6, -1.0, 1.0)
    xyz = tcp_pose7[..., :3] + a6[..., :3] * task.action_scale[0]
    rot = euler_xyz_to_mat(a6[..., 3:6] * task.action_scale[1]) @ quat_xyzw_to_mat(tcp_pose7[..., 3:7])
    out = clip_safety_box(jnp.concatenate([xyz, mat_to_quat_xyzw(rot)], -1), task)
    if not task.inner_box_low_offset:
        return out
    return jnp.concatenate([clip_inner_box(out[..., :3], tcp_pose7[..., :3], task), out[..., 3:]], -1)


def gripper_command(action: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """-1 close, +1 open, 0 hold (binary gripper with SERL's +-0.5 thresholds)."""
    if task.gripper_closed:
        return jnp.zeros(jnp.shape(action)[:-1], jnp.int32)
    g = jnp.clip(jnp.asarray(action)[..., 6], -1.0, 1.0) * task.action_scale[2]
    return jnp.where(g <= -0.5, -1, jnp.where(g >= 0.5, 1, 0)).astype(jnp.int32)


def pose_error(tcp_pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """(..., 6) what SERL's pose reward thresholds: |[xyz, |euler|] - target| (m, rad; base frame;
    franka_env.py:221-233). `task.angle_error == "wrapped"` (the SymmGrid authors' fork, franka_env.py
    `compute_reward` / `angle_diff`): the angles' difference wrapped to [0, pi] instead."""
    tcp_pose7 = jnp.asarray(tcp_pose7)
    target = jnp.asarray(task.target_pose, tcp_pose7.dtype)
    e = quat_to_euler_xyz(tcp_pose7[..., 3:7])
    pos = jnp.abs(tcp_pose7[..., :3] - target[:3])
    if task.angle_error == "wrapped":
        ang = jnp.abs(jnp.mod(e - target[3:] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    else:
        ang = jnp.abs(jnp.abs(e) - target[3:])
    return jnp.concatenate([pos, ang], -1)


def pose_reward(tcp_pose7: jnp.ndarray, task: TaskParams) -> jnp.ndarray:
    """SERL's sparse pose reward: `pose_error` < threshold elementwise."""
    ok = jnp.all(pose_error(tcp_pose7, task) < jnp.asarray(REWARD_THRESHOLD), -1)
    return ok.astype(jnp.float32)
