"""The run's configuration: one nested, frozen `TrainConfig(env, agent, symmetry, run)`, device profiles as
overrides, its JSON form, and the `train`/`study` flags generated from the dataclass fields.

The sub-configs are the libraries' own (`envs.EnvConfig`, `agents.AgentConfig` with its
`NetworkConfig`, `symmetry.SymmetryConfig`) plus `RunConfig` (seeds, sizes, schedule). A knob is one field
in one of them: its flag (`--batch-size`, `--K`, `--conv-trunk`) is derived from the field name, its
check is the dataclass's own, and `config.json` stores it. Fields the task determines (action dimension,
camera keys, the safety box the symmetry clips to, each fixed camera's homography M) are filled in by
`TrainConfig` and have no flag.

Fixed (exocentric) cameras: every camera not named wrist* is warped per copy in training with the plane->pixel M
that `fixed_camera_homography` derives on the host (once per process per task, camera, image size and mode) from
the task's compiled MjModel, `symmetry.homography` choosing "exact" (the simulated camera's intrinsics and pose,
for the plane `envs.cameras.plane_height` declares) or "calibrated" (`calibrate_fixed_camera`: RANSAC on markers
rendered on that plane). M lands in `symmetry.exo_homographies`, so the run directory's config.json holds it
for deploy; loading a config recomputes it.

`profile="auto"` picks the settings for the device it runs on and says so in the run's log: on a GPU
SERL's (128^2 images, batch 256, 200k online buffer), on a CPU a small profile that learns the task within
minutes on 2 cores (MuJoCo C physics, 32^2 images). Flags given explicitly always win over the profile.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from symmgrid_mjx.agents import AgentConfig
from symmgrid_mjx.envs import EnvConfig
from symmgrid_mjx.envs import cameras as env_cameras
from symmgrid_mjx.reward import REWARDS
from symmgrid_mjx.robot import serl
from symmgrid_mjx.symmetry import (
    Calibration,
    SymmetryConfig,
    calibrate_homography,
    camera_plane_homography,
    rescale_homography,
)

CAPACITY_UNITS = ("real", "virtual")
MASKS = ("serl", "bootstrap_timeouts")
OUT_OF_BOX = ("keep", "resample")  # of SymmetryConfig's: what training can use
PROFILE_NAMES = ("auto", "gpu", "cpu", "none")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Seeds, devices, world count, buffer sizes and the schedule of one run."""

    seed: int = 0
    num_seeds: int = 1  # seeds seed, seed+1, ... trained together (vmapped, one compile)
    devices: int = 1  # local devices the seed axis is sharded over (0: all); num_seeds must divide evenly
    profile: str = "auto"  # which defaults filled the config: auto (by the JAX backend), gpu, cpu, none
    num_worlds: int = 64  # simulated worlds per seed, stepped together
    batch_size: int = 256  # per critic update, half online, half demos
    updates_per_iter: int = 16  # critic updates per iteration (a multiple of critic_actor_ratio)
    steps_per_update: int = 1  # env steps of every world per iteration, before its updates
    online_capacity: int = 200_000
    capacity_unit: str = "real"  # online_capacity counts real transitions, or virtual entries (x K^2, the paper)
    demo_capacity: int = 10_000
    num_demos: int | None = None  # None: the task's (SERL: 20)
    learning_starts: int = 200  # online transitions before the first update (random actions until then)
    env_steps: int = 60_000  # per seed
    eval_every: int = 4096
    eval_episodes: int = 50
    iters_per_call: int = 8  # iterations per jitted call
    checkpoint_every: int = 16384
    run_dir: str = ""  # "" -> runs/<task>_K<K>_W<width>_s<seed> (a free name)
    # What rewards and ends an episode: the task's privileged success, or a learned image classifier (the folder
    # `classifier train` wrote, in `classifier`) applied on the device inside the env step, as SERL's on the robot.
    reward: str = "privileged"
    classifier: str = ""
    # The camera encoders' initial weights (SERL loads ImageNet ResNet-10 weights and freezes them; we cannot
    # download them): "" random, "pretrain" pretrained in the simulation on the task's state (`training.encoder`;
    # cached under runs/encoders, reused by every run with the same task, image size, cameras and network), or a
    # folder a pretraining wrote. `agent.network.freeze_trunk` says whether the critic may still change the trunk.
    encoder_weights: str = ""
    # The bootstrap mask: "serl" = 1 - done, the time limit included, as SERL's actors store it (franka_env.py
    # `step`: done = path length >= max or reward; async_*_drq.py: masks = 1.0 - done); "bootstrap_timeouts" =
    # 1 - terminated (a time-limit end keeps bootstrapping, the textbook form). Demos are stored alike.
    masks: str = "serl"
    # The rows of the batch axis as (K, width, seed), when they differ in K or W (a study's grid; K <= symmetry.K);
    # empty: the num_seeds seeds seed, seed+1, ... of symmetry.K and symmetry.width. K and W are data: one program.
    runs: tuple[tuple[int, float, int], ...] = ()

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"{name}={getattr(self, name)!r} is invalid; allowed: {allowed}")

        for name in ("num_seeds", "num_worlds", "batch_size", "updates_per_iter", "steps_per_update", "online_capacity",
                     "demo_capacity", "env_steps", "eval_every", "eval_episodes", "iters_per_call",
                     "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise bad(name, "a positive integer")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise bad("seed", "a non-negative integer")
        if self.reward not in REWARDS:
            raise bad("reward", ", ".join(REWARDS))
        if (self.reward == "classifier") != bool(self.classifier):
            raise ValueError(f"reward={self.reward!r} with classifier={self.classifier!r} is invalid; allowed: "
                             "--reward classifier --classifier DIR, or neither")
        if not isinstance(self.encoder_weights, str):
            raise bad("encoder_weights", "'', 'pretrain' or an encoder folder")
        if self.masks not in MASKS:
            raise bad("masks", ", ".join(MASKS))
        if self.capacity_unit not in CAPACITY_UNITS:
            raise bad("capacity_unit", ", ".join(CAPACITY_UNITS))
        if self.profile not in PROFILE_NAMES:
            raise bad("profile", ", ".join(PROFILE_NAMES))
        if self.batch_size % 2:
            raise bad("batch_size", "an even number (half online, half demos)")
        if not isinstance(self.devices, int) or self.devices < 0:
            raise bad("devices", "0 (all local devices) or a positive integer")
        if not isinstance(self.learning_starts, int) or self.learning_starts < 0:
            raise bad("learning_starts", "a non-negative integer")
        if self.num_demos is not None and (not isinstance(self.num_demos, int) or self.num_demos < 1):
            raise bad("num_demos", "a positive integer")
        runs = tuple((int(k), float(w), int(sd)) for k, w, sd in self.runs)
        for k, w, sd in runs:
            if k < 1 or not 0.0 < w < float("inf") or sd < 0:
                raise ValueError(f"run (K={k}, width={w}, seed={sd}) is invalid; allowed: K >= 1, width > 0, seed >= 0")
        object.__setattr__(self, "runs", runs)
        if runs:  # the batch axis is the runs
            object.__setattr__(self, "num_seeds", len(runs))
        if self.devices > 1 and self.num_seeds % self.devices:
            raise bad("devices", f"a divisor of num_seeds={self.num_seeds} (each device trains whole runs)")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run is: the simulation, the agent, the symmetry and the run's sizes and schedule."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    symmetry: SymmetryConfig = dataclasses.field(default_factory=SymmetryConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)

    def __post_init__(self) -> None:
        """Fill in what the task determines, so every TrainConfig is consistent."""
        params = self.env.params
        cams = self.env.camera_names
        exo = tuple((c, tuple(fixed_camera_homography(self.env.task, c, self.env.image_size,
                                                      self.symmetry.homography).ravel()))
                    for c in cams if not c.startswith(serl.EGOCENTRIC_PREFIX))
        # (The conv lowering depends on the devices: `training.programs.make_setup` sets it.)
        net = dataclasses.replace(self.agent.network, action_dim=params.action_dim, image_keys=tuple(cams))
        object.__setattr__(self, "agent", dataclasses.replace(self.agent, network=net))
        sym = dataclasses.replace(self.symmetry, box_low=tuple(params.box_low[:2]), box_high=tuple(params.box_high[:2]),
                                  box_frame="base", exo_homographies=exo)
        for k, w, _ in self.run.runs:  # each run's K and W as data; symmetry.K bounds K (a shape where resampling)
            dataclasses.replace(sym, K=k, width=w)
            if k > sym.K:
                raise ValueError(f"run K={k} is invalid; allowed: K <= symmetry.K={sym.K} (the largest K of the grid)")
        object.__setattr__(self, "symmetry", sym)
        if self.symmetry.out_of_box not in OUT_OF_BOX:
            raise ValueError(f"out_of_box={self.symmetry.out_of_box!r} is invalid; allowed: {', '.join(OUT_OF_BOX)} "
                             "(mask needs masked losses, which RLPD lacks)")
        if self.run.updates_per_iter % self.agent.critic_actor_ratio:
            raise ValueError(f"updates_per_iter={self.run.updates_per_iter!r} is invalid; allowed: a multiple of "
                             f"critic_actor_ratio={self.agent.critic_actor_ratio}")

    @property
    def task(self) -> str:
        return self.env.task

    def rows(self) -> tuple[tuple[int, float, int], ...]:
        """(K, width, seed) of each row of the batch axis, in order."""
        if self.run.runs:
            return self.run.runs
        s = self.symmetry
        return tuple((s.K, s.width, self.run.seed + i) for i in range(self.run.num_seeds))

    def env_steps_per_call(self) -> int:
        """Transitions each row collects per jitted call."""
        r = self.run
        return r.iters_per_call * r.steps_per_update * r.num_worlds

    def max_transitions(self) -> int:
        """The most transitions a row can insert in the run (the loop stops at the first call past env_steps)."""
        per_call = self.env_steps_per_call()
        return -(-self.run.env_steps // per_call) * per_call

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        return from_dict(cls, d)

    def with_overrides(self, overrides: Mapping[str, Any]) -> TrainConfig:
        """A copy with dotted-path overrides applied, e.g. {"run.batch_size": 64, "env.image_size": 32}."""
        d = self.to_dict()
        for path, v in overrides.items():
            node = d
            *parents, leaf = path.split(".")
            for p in parents:
                node = node[p]
            if leaf not in node:
                raise ValueError(f"config field {path!r} is invalid; allowed: one of {sorted(field_paths())}")
            node[leaf] = v
        return from_dict(TrainConfig, d)


# ----------------------------------------------------------------------------------------------
# Fixed cameras' M (host, NumPy/OpenCV).

CALIBRATION_RES = (256, 512)  # markers are rendered at 4x the learning resolution, clipped to this range


def fixed_camera_homography(task: str, camera: str, image_size: int, mode: str = "exact") -> np.ndarray:
    """The 3x3 M (base-frame plane xy -> pixels of the image_size^2 image, M[2,2] = 1) a run of `task` warps the
    fixed `camera` with: "exact" from the simulated camera (`envs.cameras.fixed_camera_geometry`), or
    "calibrated" (`calibrate_fixed_camera`). One-line errors for an unknown, moving or plane-blind camera."""
    if mode not in ("exact", "calibrated"):
        raise ValueError(f"homography={mode!r} is invalid; allowed: exact, calibrated")
    return np.asarray(_fixed_camera_homography(task, camera, int(image_size), mode)).reshape(3, 3)


@functools.lru_cache(maxsize=32)
def _fixed_camera_homography(task: str, camera: str, image_size: int, mode: str) -> tuple[float, ...]:
    geo = env_cameras.fixed_camera_geometry(task, camera, image_size)  # checks the camera in either mode
    if mode == "calibrated":
        return tuple(calibrate_fixed_camera(task, camera, image_size).M.ravel())
    r_wc, t_wc = geo.opencv_pose()
    return tuple(camera_plane_homography(geo.intrinsics, r_wc, t_wc, geo.plane_z).ravel())


def calibrate_fixed_camera(task: str, camera: str, image_size: int, points: np.ndarray | None = None) -> Calibration:
    """M as a user calibrates a real camera: a red marker rendered on the task's plane at each known point
    (default: 20 on a 5 x 4 grid, 0.24 x 0.4 m around the task's target, the robot at home, so it hides some),
    its detected centroid paired with the point, `cv2.findHomography` RANSAC (1 px threshold) at 4x the learning
    resolution, then rescaled to image_size. The errors in the `Calibration` are at the calibration resolution."""
    if points is None:
        target = serl.get_task_params(task).target_pose
        points = env_cameras.calibration_points((target[0], target[1]))
    lo, hi = CALIBRATION_RES
    res = max(image_size, min(max(4 * image_size, lo), hi))
    pix = env_cameras.render_marker_centroids(task, camera, points, res)
    seen = np.all(np.isfinite(pix), 1)
    if seen.sum() < 4:
        raise ValueError(f"camera {camera!r} sees {int(seen.sum())} of {len(pix)} calibration markers of task "
                         f"{task!r}; allowed: points at least 4 of which it sees")
    cal = calibrate_homography(np.asarray(points)[seen], pix[seen], ransac_threshold=1.0)
    return dataclasses.replace(cal, M=rescale_homography(cal.M, (res, res), (image_size, image_size)))


# Device profiles: dotted-path overrides of the defaults; explicit flags override these in turn.
PROFILES: dict[str, dict[str, Any]] = {
    "gpu": {"run.num_worlds": 64, "env.image_size": 128, "run.batch_size": 256, "run.updates_per_iter": 16,
            "run.online_capacity": 200_000, "run.eval_episodes": 50, "run.eval_every": 4096,
            "run.env_steps": 60_000, "run.iters_per_call": 8, "run.checkpoint_every": 16384,
            "agent.network.conv_trunk": "patch4"},
    # 2 CPU cores: the time goes to critic updates (4 per step of 8 worlds); three seeds first reached 0.8 eval
    # success at 9-15k env steps; seed 0 first reached 0.9 at 15-16k (8 eval episodes, so a late 3/8 happens).
    "cpu": {"run.num_worlds": 8, "env.image_size": 32, "run.batch_size": 64, "run.updates_per_iter": 4,
            "run.online_capacity": 20_000, "run.eval_episodes": 8, "run.eval_every": 1000, "run.env_steps": 20_000,
            "run.iters_per_call": 1, "run.checkpoint_every": 4000, "env.impl": "c"},
}


# Per-task defaults, under the profiles: the SymmGrid paper's best grid where it differs from peg's K = 27, W = 0.3
# (object relocation: K = 3 at W = 0.175, its Table/Fig. of the K x W sweep; K = 27 and W = 0.3 were worse).
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    # SERL's frozen pretrained encoder: relocation is the task whose success hangs on an object only the cameras see.
    # Not SERL's: behaviour cloning on the demo rows. Without it RLPD never lifted the ball in 10-20k env steps
    # (CPU profile, and an H100 in the robot's regime); with it the CPU profile's eval reached 0.75 by 4k.
    "object_relocation": {"symmetry.K": 3, "symmetry.width": 0.175, "run.encoder_weights": "pretrain",
                          "agent.network.freeze_trunk": True, "agent.bc_weight": 1.0},
}


def resolve_profile(overrides: Mapping[str, Any], platform: str) -> TrainConfig:
    """Defaults <- the task's (`TASK_DEFAULTS`) <- the profile for `platform` ("gpu"/"cpu", or the one
    `run.profile` names) <- `overrides` (dotted paths). The chosen profile is recorded in `run.profile`."""
    choice = overrides.get("run.profile", "auto")
    name = platform if choice == "auto" else choice
    task = overrides.get("env.task", EnvConfig().task)
    merged = {**TASK_DEFAULTS.get(task, {}), **PROFILES.get(name, {}), **overrides, "run.profile": name}
    return TrainConfig().with_overrides(merged)


def load_run_config(run_dir: str | Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ValueError(f"--resume {str(run_dir)!r} is invalid; allowed: a run directory (one with config.json)")
    return TrainConfig.from_dict(json.loads(path.read_text()))


# ----------------------------------------------------------------------------------------------
# Nested dataclasses <-> plain dicts, and the flags generated from their fields.

# Fields the task, the trainer or the study fills in: no flag.
DERIVED = frozenset({"run.runs", "agent.network.action_dim", "agent.network.image_keys", "agent.network.conv_lowering",
                     "symmetry.box_low", "symmetry.box_high", "symmetry.box_frame", "symmetry.workspace_limit",
                     "symmetry.exo_homographies"})


def to_dict(obj: Any) -> Any:
    """A (nested) dataclass as JSON-ready dicts; tuples become lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    return obj


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_dataclass_type(t: Any) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def from_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """Inverse of `to_dict`: builds nested dataclasses, lists back to tuples; unknown keys are an error."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} fields {unknown} are invalid; allowed: {sorted(names)}")
    kw = {}
    for k, v in d.items():
        t = hints[k]
        if _is_dataclass_type(t) and isinstance(v, Mapping):
            v = from_dict(t, v)
        elif isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kw[k] = v
    return cls(**kw)


def field_paths(cls: type = TrainConfig, prefix: str = "") -> dict[str, Any]:
    """{dotted path: type} of every leaf field (nested dataclasses flattened)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        t = _hints(cls)[f.name]
        path = prefix + f.name
        if _is_dataclass_type(t):
            out.update(field_paths(t, path + "."))
        else:
            out[path] = t
    return out


def _parser_for(t: Any, flag: str) -> tuple[Any, dict[str, Any]]:
    """(argparse type, extra add_argument kwargs) for a field type."""
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin in (typing.Union, types.UnionType) and type(None) in args:  # X | None
        (inner,) = [a for a in args if a is not type(None)]
        base, extra = _parser_for(inner, flag)
        return (lambda s: None if s.lower() == "none" else base(s)), {**extra, "metavar": "VALUE|none"}
    if origin is typing.Literal:
        return str, {"choices": list(args)}
    if origin is tuple:
        item = args[0] if args else str

        def parse(s: str) -> tuple:
            if s.lower() in ("", "none"):
                return ()
            try:
                return tuple(item(x) for x in s.split(","))
            except ValueError:
                raise argparse.ArgumentTypeError(f"{flag}={s!r} is invalid; allowed: comma-separated "
                                                 f"{item.__name__} values") from None
        return parse, {"metavar": "A,B,..."}
    if t is bool:
        return None, {"action": argparse.BooleanOptionalAction}
    if t in (int, float, str):
        def typed(s: str, t: Any = t) -> Any:
            try:
                return t(s)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{flag}={s!r} is invalid; allowed: a {t.__name__}") from None
        return typed, {"metavar": t.__name__.upper()}
    raise TypeError(f"config field type {t!r} has no flag parser")


def config_flags() -> dict[str, str]:
    """{flag: dotted path} of every user-settable field; flag names are the field names, unique."""
    flags: dict[str, str] = {}
    for path in field_paths():
        if path in DERIVED:
            continue
        flag = flag_of(path)
        if flag in flags:
            raise AssertionError(f"config fields {flags[flag]!r} and {path!r} would share the flag {flag}")
        flags[flag] = path
    return flags


def add_config_args(p: argparse.ArgumentParser, exclude: frozenset[str] = frozenset()) -> None:
    """One flag per user-settable config field (but the dotted paths in `exclude`), grouped by sub-config; an
    unset flag is absent from the parsed namespace (so profiles fill it)."""
    paths = field_paths()
    defaults = {path: v for path, v in _flat_values(TrainConfig())}
    groups: dict[str, argparse._ArgumentGroup] = {}
    for flag, path in config_flags().items():
        if path in exclude:
            continue
        section = path.split(".")[0]
        g = groups.setdefault(section, p.add_argument_group(f"{section} ({_SECTION_HELP[section]})"))
        typ, extra = _parser_for(paths[path], flag)
        kw: dict[str, Any] = {"dest": path, "default": argparse.SUPPRESS,
                              "help": f"default {defaults[path]!r}" + (" (before the profile)" if any(
                                  path in pr for pr in PROFILES.values()) else "")}
        if typ is not None:
            kw["type"] = typ
        kw.update(extra)
        g.add_argument(flag, **kw)


_SECTION_HELP = {"env": "the simulation", "agent": "RLPD and its networks",
                 "symmetry": "the SymmGrid copies", "run": "seeds, sizes and schedule"}


def _flat_values(obj: Any, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out += _flat_values(v, prefix + f.name + ".")
        else:
            out.append((prefix + f.name, v))
    return out


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The dotted-path overrides the user gave on the command line."""
    paths = set(config_flags().values())
    return {k: v for k, v in vars(args).items() if k in paths}


def flag_of(path: str) -> str:
    return "--" + path.rsplit(".", 1)[-1].replace("_", "-")
