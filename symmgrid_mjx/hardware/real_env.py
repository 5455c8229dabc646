"""`RealFrankaEnv`: SERL's FR3 gym env over the franka_server protocol, matching the simulated task.

Owns the robot-side episode loop: the observation dict the policy sees (`state` (19,) float32 from
`serl.flat_state` relative to the pose measured at reset, one (128, 128, 3) uint8 RGB image per task
camera), the action semantics (`serl.commanded_pose` + safety box, `serl.gripper_command` with SERL's
binary gripper state), 10 Hz pacing of the whole loop (observation fetch and the caller's policy
included), SERL's requests (`/clearerr` before every `/pose`), SERL's reset request for request
(`RealFrankaEnv.reset`: the task's COMPLIANCE / PRECISION parameters, gripper, lift, interpolated move to
the reset goal with SERL's `euler_2_quat` orientation, a joint reset every 200 resets), the episode limit
and the reward (`serl.pose_reward` for peg insertion). All pose math is `symmgrid_mjx.robot.serl`'s, jitted
once here; task configs are `serl.TASK_PARAMS` (or a preset / JSON file: `serl.load_task_params`). A
non-finite action is never sent: the env holds the measured pose and raises `NonFiniteActionError`.

SERL citations are rail-berkeley/serl cd5f7e7, serl_robot_infra/franka_env/envs/: franka_env.py,
peg_env/franka_peg_insert.py, cable_env/franka_cable_route.py, bin_relocation_env/franka_bin_relocation.py.
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import gymnasium as gym
import jax
import numpy as np

from symmgrid_mjx.hardware.cameras import CameraSource, OpenCVCamera, RobotImageCamera, process_frame
from symmgrid_mjx.hardware.client import FrankaClient, RobotError, RobotState
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import serl
from symmgrid_mjx.robot.update_param import check_serl_params, impedance_to_serl

# SERL's wrapper math, jitted once per process (the TaskParams argument is static and hashable).
_flat_state = jax.jit(serl.flat_state)
_commanded_pose = jax.jit(serl.commanded_pose, static_argnums=2)
_gripper_command = jax.jit(serl.gripper_command, static_argnums=1)
_pose_reward = jax.jit(serl.pose_reward, static_argnums=1)
_reset_pose6 = jax.jit(serl.reset_pose6, static_argnums=0)
_serl_reset_pose7 = jax.jit(serl.serl_reset_pose7)


class Clock(Protocol):
    """What paces the control loop: the `time` module, or a test's virtual clock."""

    def monotonic(self) -> float: ...

    def sleep(self, seconds: float, /) -> None: ...


OVERRUN_TOLERANCE_S = 0.005  # a step period (observation to observation) longer than 1/hz + this overran
FETCH_HISTORY = 5  # the observation fetch is started the median of the last this many fetch times early
# SERL's reset timing (the waypoint count is int(timeout * hz), each followed by 1/hz s).
JOINT_RESET_CYCLE = 200  # franka_env.py:106 `self.joint_reset_cycle = 200`
LIFT_S = 1.0  # franka_peg_insert.py:30 (and cable, bin) `interpolate_move(reset_pose, timeout=1)`
RESET_MOVE_S = 1.5  # franka_env.py:314, 317 `interpolate_move(reset_pose, timeout=1.5)`
HOLD_S = 0.5  # franka_peg_insert.py:24 `time.sleep(0.5)` after commanding the measured pose
POSE_REWARD_TASKS = ("peg_insert",)  # SERL rewards these by the pose; cable and bin by an image classifier
PRECISION_S = 0.5  # franka_env.py:295 after /update_param PRECISION_PARAM
JOINT_RESET_S = 0.5  # franka_env.py:301 after /jointreset
RESET_OPTIONS = ("task_id", "joint_reset")


class NonFiniteActionError(ValueError):
    """The policy produced a NaN/inf action; the env held the pose and sent nothing else."""


def env_spec_dict(task: str, image_size: int = 128) -> dict[str, Any]:
    """The policy spec (symmgrid_mjx.policy.PolicySpec dict form) this env's observations satisfy."""
    p = serl.get_task_params(task)
    obs = {"state": {"shape": [serl.STATE_DIM], "dtype": "float32"}}
    obs |= {c: {"shape": [image_size, image_size, 3], "dtype": "uint8"} for c in p.cameras}
    return {"task": p.name, "action_dim": p.action_dim, "observations": obs}


def _f32(x: Any) -> np.ndarray:
    return np.asarray(x, np.float32)


def _rot_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle (rad) between two xyzw quaternions."""
    q1, q2 = q1 / np.linalg.norm(q1), q2 / np.linalg.norm(q2)
    return float(2.0 * np.arccos(np.clip(abs(np.dot(q1, q2)), 0.0, 1.0)))


def _param_body(value: Mapping[str, float] | ctl.ImpedanceParams | None, default: serl.ParamSet,
                what: str) -> dict[str, float]:
    """The `/update_param` body: the task's SERL dict (`default`), or `value` (SERL names, or all of an
    ImpedanceParams' fields); ValueError (one line) for a name or value SERL's controller refuses."""
    body = dict(default) if value is None else (
        impedance_to_serl(value) if isinstance(value, ctl.ImpedanceParams) else dict(value))
    try:
        check_serl_params(body)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None
    return body


class RealFrankaEnv(gym.Env):
    """SERL's FR3 env (wrappers GripperClose -> RelativeFrame -> Quat2Euler -> flatten) on a robot.

    `robot`: a FrankaClient or its URL. Cameras: `cameras` (name -> CameraSource) if given, else one
    `OpenCVCamera` per entry of `camera_ids` (name -> cv2 device id), else the robot server's
    `/getimage` route (our fake robot). `reward_fn(obs) -> float` (the observation dict, images included;
    e.g. `reward.RewardClassifier`) is required for tasks whose SERL reward is a learned classifier (cable
    routing, relocation); peg insertion uses the pose reward unless one is given.
    `params` replaces the task's SERL parameters (same name; e.g. `gripper="robotiq"`, or
    `serl.get_task_params(task, "fractalserl")`); `params_file` loads them from JSON (`serl.load_task_params`:
    a user's recorded target and reset poses on top of a preset). A gripper reading outside the configured
    gripper's range (`serl.check_gripper_reading`) is refused with a ValueError. `compliance` / `precision`
    replace the task's COMPLIANCE_PARAM / PRECISION_PARAM (SERL names or an ImpedanceParams). Resets joint-reset
    every `joint_reset_period`-th time (SERL: 200; 0 never). `sleep` does SERL's fixed waits (the reset's
    and the gripper's); tests may pass a faster one: the requests stay the same. `clock` (`monotonic()`,
    `sleep()`; the `time` module) paces the control loop; tests may pass a virtual one.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        robot: FrankaClient | str = "http://127.0.0.1:5000/",
        task: str = "peg_insert",
        *,
        cameras: Mapping[str, CameraSource] | None = None,
        camera_ids: Mapping[str, int | str] | None = None,
        image_size: int = 128,
        hz: float = serl.CONTROL_HZ,
        max_episode_steps: int | None = None,
        randomize_reset: bool = True,
        reset_tolerance: tuple[float, float] = (0.02, 0.1),
        gripper_sleep_s: float = 0.6,
        joint_reset_period: int = JOINT_RESET_CYCLE,
        reward_fn: Callable[[dict[str, np.ndarray]], float] | None = None,
        token: str | None = None,
        compliance: Mapping[str, float] | ctl.ImpedanceParams | None = None,
        precision: Mapping[str, float] | ctl.ImpedanceParams | None = None,
        params: serl.TaskParams | None = None,
        params_file: str | os.PathLike | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Clock = time,
    ) -> None:
        if params is not None and params_file is not None:
            raise ValueError(f"params and params_file={str(params_file)!r} are both given; allowed: one of them")
        if params_file is not None:
            params = serl.load_task_params(params_file)
        self.task = serl.get_task_params(task) if params is None else params
        if self.task.name != task:
            raise ValueError(f"params.name={self.task.name!r} is invalid; allowed: the task {task!r}")
        if hz <= 0 or image_size < 8:
            raise ValueError(f"hz={hz!r} must be > 0 and image_size={image_size!r} >= 8")
        if isinstance(joint_reset_period, bool) or not isinstance(joint_reset_period, int) or joint_reset_period < 0:
            raise ValueError(f"joint_reset_period={joint_reset_period!r} is invalid; allowed: an integer >= 0 "
                             f"(0: never; SERL: {JOINT_RESET_CYCLE})")
        if reward_fn is None and task not in POSE_REWARD_TASKS:
            raise ValueError(f"task {task!r} has a learned-classifier reward in SERL; pass reward_fn")
        self.compliance = _param_body(compliance, self.task.compliance_param, "compliance")
        self.precision = _param_body(precision, self.task.precision_param, "precision")
        self.client = robot if isinstance(robot, FrankaClient) else FrankaClient(robot, token=token)
        self.image_size = image_size
        self.hz = float(hz)
        self.period = 1.0 / hz
        self.max_episode_steps = max_episode_steps or self.task.max_episode_steps
        self.randomize_reset = randomize_reset
        self.reset_tolerance = reset_tolerance
        self.gripper_sleep_s = gripper_sleep_s
        self.joint_reset_period = joint_reset_period
        self.cycle_count = 0  # SERL's reset counter (franka_env.py:155, 327-330)
        self.task_id: int | None = self.task.task_id  # the relocation's tray (franka_bin_relocation.py:23)
        self.reward_fn = reward_fn
        self._sleep = sleep
        self._clock = clock

        names = self.task.cameras
        if cameras is not None:
            self.cameras = dict(cameras)
        elif camera_ids is not None:
            self.cameras = {n: OpenCVCamera(n, camera_ids[n]) for n in names if n in camera_ids}
        else:
            self.cameras = {n: RobotImageCamera(n, self.client) for n in names}
        if set(self.cameras) != set(names):
            raise ValueError(f"task {task!r} needs cameras {list(names)}; got {sorted(self.cameras)}")

        box = gym.spaces.Box
        spaces: dict[str, gym.Space] = {"state": box(-np.inf, np.inf, (serl.STATE_DIM,), np.float32)}
        spaces |= {n: box(0, 255, (image_size, image_size, 3), np.uint8) for n in names}
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = box(-1.0, 1.0, (self.task.action_dim,), np.float32)

        self.last_state: RobotState = self.client.get_state()  # fails fast, one line, if unreachable
        # `gripper_pose` is the server's reading unscaled, as SERL's FrankaEnv passes it (metres for the
        # Franka hand, 0..255 for a Robotiq): refuse one the configured gripper cannot give.
        serl.check_gripper_reading(self.last_state.gripper_pos, self.task.gripper)
        self.reset_pose7: np.ndarray | None = None
        self.episodes = 0
        self.steps = 0
        self.overruns = 0
        self.nonfinite_actions = 0
        self._active = False
        # SERL's `gripper_binary_state` (franka_env.py `__init__`: 0, open): what the last gripper command
        # left; toggles are decided on it, not on the reading (whose units depend on the gripper).
        self.gripper_closed = False
        self._t_obs: float | None = None  # when the last observation (reset's or step's) was complete
        self._fetch_times: collections.deque[float] = collections.deque(maxlen=FETCH_HISTORY)
        self._warm_up()

    # ------------------------------------------------------------------ helpers
    def spec_dict(self) -> dict[str, Any]:
        return env_spec_dict(self.task.name, self.image_size)

    def _warm_up(self) -> None:
        """Compile the jitted SERL functions and read each camera once now (a first frame can be slow),
        not inside the first 100 ms step nor in the fetch time the pacing learns from."""
        for name, cam in self.cameras.items():
            process_frame(cam.read(), self.image_size, crop=name not in self.task.uncropped_cameras)
        s = self.last_state
        _flat_state(_f32(s.pose), _f32(s.vel), _f32(s.force), _f32(s.torque), _f32(s.gripper_pos),
                    _f32(s.pose))
        a = np.zeros(self.task.action_dim, np.float32)
        _commanded_pose(a, _f32(s.pose), self.task)
        _gripper_command(a, self.task)
        _pose_reward(_f32(s.pose), self.task)
        _serl_reset_pose7(_reset_pose6(self.task, 0))
        _reset_pose6(self.task, 0, _f32(np.zeros(2)), np.float32(0.0))

    def _reset_goal6(self) -> tuple[np.ndarray, int]:
        """SERL's reset goal (config Euler angles) and its tray, drawn as the sim's `Env._sample_reset_pose6`
        draws them: `serl.reset_pose6` on tray `task_id` (None: a random tray), randomised (xy +-random_xy,
        the target's Euler angles with rz +-random_rz; franka_env.py:304-313) where the task is (RANDOM_RESET)."""
        p, rng = self.task, self.np_random
        tray = self.task_id
        if tray is None:
            tray = int(rng.integers(p.num_trays)) if self.randomize_reset and p.num_trays else 0
        if not (self.randomize_reset and p.random_reset):
            return np.asarray(_reset_pose6(p, tray), np.float64), tray
        dxy = rng.uniform(-p.random_xy, p.random_xy, 2)
        drz = rng.uniform(-p.random_rz, p.random_rz)
        return np.asarray(_reset_pose6(p, tray, _f32(dxy), np.float32(drz)), np.float64), tray

    def set_task_id(self, task_id: int | None) -> None:
        """SERL's `FrankaBinRelocation.set_task_id` (franka_bin_relocation.py:125-126): the tray the next
        resets go to (0 forward, 1 backward; None: a random one each reset, not SERL's)."""
        n = max(self.task.num_trays, 1)
        if task_id is not None and (isinstance(task_id, bool) or not isinstance(task_id, int | np.integer)
                                    or not 0 <= task_id < n):
            raise ValueError(f"task_id={task_id!r} is invalid for {self.task.name}; allowed: None or 0..{n - 1}")
        self.task_id = None if task_id is None else int(task_id)

    def _sleep_until(self, t_end: float) -> bool:
        """Sleep to `t_end` (monotonic); False if it had already passed (an overrun)."""
        left = t_end - self._clock.monotonic()
        if left > 0:
            self._clock.sleep(left)
            return True
        return False

    def _send_pose(self, pose7: np.ndarray) -> None:
        """SERL's `_send_pos_command` (franka_env.py:381-386): `/clearerr`, then `/pose` with the values as
        float32, every time (this is how SERL recovers from a reflex stop mid-episode)."""
        self.client.clear_error()
        self.client.send_pose(np.asarray(pose7, np.float32))

    def _interpolate_move(self, goal7: np.ndarray, timeout: float) -> RobotState:
        """SERL's `interpolate_move` (franka_env.py:277-285): `/getstate`, then `int(timeout * hz)` poses
        linearly from the reading to `goal7` (all 7 values, the quaternion too, not normalised), each sent
        as `_send_pose` and followed by 1/hz s; then `/getstate`, which is returned."""
        start = self.client.get_state().pose
        for p in np.linspace(start, np.asarray(goal7, np.float64), int(timeout * self.hz)):
            self._send_pose(p)
            self._sleep(1.0 / self.hz)
        return self.client.get_state()

    def _gripper(self, cmd: int) -> bool:
        """SERL's binary `_send_gripper_command` (franka_env.py): `cmd` < 0 closes only if the last command
        left the gripper open, > 0 opens only if closed; after a command it blocks `gripper_sleep_s`
        (SERL: 0.6 s, franka_env.py:396, 404). True if a command was sent."""
        if cmd < 0 and not self.gripper_closed:
            self.client.close_gripper()
        elif cmd > 0 and self.gripper_closed:
            self.client.open_gripper()
        else:
            return False
        self.gripper_closed = cmd < 0
        self._sleep(self.gripper_sleep_s)
        return True

    def _fetched(self, t_start: float) -> float:
        """Book an observation fetch begun at `t_start` (monotonic) and just completed; its duration, s."""
        self._t_obs = self._clock.monotonic()
        self._fetch_times.append(min(self._t_obs - t_start, self.period))
        return self._t_obs - t_start

    def fetch_estimate_s(self) -> float:
        """The median of the recent observation fetch times (/getstate + cameras), s; 0 before any."""
        return float(np.median(self._fetch_times)) if self._fetch_times else 0.0

    def _observe(self, state: RobotState) -> dict[str, np.ndarray]:
        assert self.reset_pose7 is not None
        s = _flat_state(_f32(state.pose), _f32(state.vel), _f32(state.force), _f32(state.torque),
                        _f32(state.gripper_pos), _f32(self.reset_pose7))
        obs = {"state": np.asarray(s, np.float32)}
        for name, cam in self.cameras.items():
            crop = name not in self.task.uncropped_cameras  # franka_bin_relocation.py:82-88: front uncropped
            obs[name] = process_frame(cam.read(), self.image_size, crop=crop)
        return obs

    def _reward(self, state: RobotState, obs: dict[str, np.ndarray]) -> float:
        """SERL's success reward: `reward_fn(obs)` (its classifier wrapper's `reward_func(obs)`, e.g.
        `reward.RewardClassifier`, the very function training runs in the sim) or else the pose reward."""
        if self.reward_fn is not None:
            return float(self.reward_fn(obs))
        return float(_pose_reward(_f32(state.pose), self.task))

    def hold(self) -> np.ndarray:
        """Command the measured pose (the arm stops where it is); the gripper is left unchanged."""
        state = self.client.get_state()
        self._send_pose(state.pose)
        self.last_state = state
        return state.pose

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """SERL's reset, request for request: FrankaEnv.reset (franka_env.py:322-339) through the task's
        `go_to_rest` (franka_peg_insert.py:16-33; cable, bin alike) and FrankaEnv.go_to_rest (l.287-320):

        1. `/update_param` COMPLIANCE (l.323); count the reset, a joint reset every `joint_reset_period`-th
           (l.327-330);
        2. the task's gripper command (peg, cable close on the held object, bin opens; SERL's binary state
           sends it only on a change, then waits 0.6 s), `/getstate`, hold it (`/clearerr` + `/pose`), 0.5 s;
        3. `/getstate`, lift `reset_lift` m (peg 0.10, cable and bin 0.05) in 10 poses over 1 s;
        4. `/update_param` PRECISION, 0.5 s; a joint reset if due (`/jointreset`, 0.5 s);
        5. 15 poses over 1.5 s to the reset goal (`serl.reset_pose6`, randomised as the task is; its
           orientation from `serl.serl_reset_quat`, SERL's `euler_2_quat` quirk: ry's sign flips as the robot
           reads it, the sim's reset does the same);
        6. `/update_param` COMPLIANCE, `/clearerr`, `/getstate`: the observation and RelativeFrame's origin.

        No wait for convergence (SERL has none; the arm may still be settling, on the fake robot ~1.3 cm and
        up to ~0.09 rad off): `info["reset_error"]` is the observed pose's (m, rad) from the goal,
        `info["reset_converged"]` whether both are under `reset_tolerance`; `info["task_id"]` the tray used.
        Options: "task_id" (the relocation's tray, kept for later resets as SERL's `set_task_id`),
        "joint_reset" (True: joint-reset now, as SERL's `reset(joint_reset=True)`).
        """
        super().reset(seed=seed)
        opts = dict(options or {})
        bad = [k for k in opts if k not in RESET_OPTIONS]
        if bad:
            raise ValueError(f"reset option {bad[0]!r} is invalid; allowed: {', '.join(RESET_OPTIONS)}")
        if "task_id" in opts:
            self.set_task_id(opts["task_id"])
        joint_reset = opts.get("joint_reset", False)
        if not isinstance(joint_reset, bool | np.bool_):
            raise ValueError(f"joint_reset={joint_reset!r} is invalid; allowed: True, False")
        c = self.client
        c.update_param(self.compliance)
        self.cycle_count += 1
        if self.joint_reset_period and self.cycle_count % self.joint_reset_period == 0:
            self.cycle_count = 0
            joint_reset = True
        # The task's go_to_rest: gripper, hold the measured pose, lift clear of the slot / tray.
        if self.task.reset_gripper_cmd:
            self._gripper(self.task.reset_gripper_cmd)
        self._send_pose(c.get_state().pose)
        self._sleep(HOLD_S)
        lift = c.get_state().pose.copy()
        lift[2] += self.task.reset_lift
        self._interpolate_move(lift, LIFT_S)
        # FrankaEnv.go_to_rest: PRECISION, the joint reset, the move to the reset goal, COMPLIANCE.
        c.update_param(self.precision)
        self._sleep(PRECISION_S)
        if joint_reset:
            c.joint_reset()
            self._sleep(JOINT_RESET_S)
        target6, tray = self._reset_goal6()
        target7 = np.asarray(_serl_reset_pose7(_f32(target6)), np.float64)
        self._interpolate_move(target7, RESET_MOVE_S)
        c.update_param(self.compliance)
        c.clear_error()  # FrankaEnv.reset: self._recover()
        t_fetch = self._clock.monotonic()
        state = c.get_state()
        serl.check_gripper_reading(state.gripper_pos, self.task.gripper)
        self.reset_pose7 = state.pose.copy()  # RelativeFrame origin: the pose measured at reset
        obs = self._observe(state)
        self._fetched(t_fetch)
        self.last_state = state
        self.steps = 0
        self.episodes += 1
        self._active = True
        err = (float(np.linalg.norm(state.pose[:3] - target7[:3])), _rot_angle(state.pose[3:], target7[3:]))
        info = {
            "reset_target_pose": target7, "reset_target_pose6": target6, "reset_pose": self.reset_pose7,
            "reset_error": err, "task_id": tray, "joint_reset": bool(joint_reset),
            "reset_converged": err[0] < self.reset_tolerance[0] and err[1] < self.reset_tolerance[1],
        }
        return obs, info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """SERL's FrankaEnv.step: the gripper command (blocking on a toggle), `/clearerr` + `/pose`, then
        the observation. Paced so that observations come every 1/hz s from the previous one (reset's
        or step's), the caller's policy time included: the fetch starts its estimated duration (the
        median of the last FETCH_HISTORY) early, and a faster one waits for the period to end.
        `info["step_s"]` is that period; a step longer than 1/hz + OVERRUN_TOLERANCE_S counts in
        `overruns` (`info["overrun"]`), except one that waited for the gripper as SERL does."""
        if not self._active:
            raise RuntimeError("RealFrankaEnv.step called before reset() or after the episode ended")
        t0 = self._clock.monotonic()
        t_prev = self._t_obs if self._t_obs is not None else t0
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (self.task.action_dim,):
            raise ValueError(f"action shape {np.shape(action)}; expected ({self.task.action_dim},)")
        if not np.all(np.isfinite(a)):
            self._refuse(f"non-finite action {np.round(a, 4).tolist()} at step {self.steps}")
        a32 = _f32(np.clip(a, -1.0, 1.0))
        cur = self.last_state
        target = np.asarray(_commanded_pose(a32, _f32(cur.pose), self.task), np.float64)
        if not np.all(np.isfinite(target)):
            self._refuse(f"non-finite commanded pose at step {self.steps}")
        grip = int(_gripper_command(a32, self.task))
        toggled = self._gripper(grip)  # SERL sends the gripper command before the pose
        self._send_pose(target)
        if not toggled:
            self._sleep_until(t_prev + self.period - self.fetch_estimate_s())

        t_fetch = self._clock.monotonic()
        state = self.client.get_state()
        obs = self._observe(state)
        fetch_s = self._fetched(t_fetch)
        if not toggled and self._sleep_until(t_prev + self.period):  # a fetch faster than estimated
            self._t_obs = self._clock.monotonic()  # never faster than 1/hz
        step_s = self._t_obs - t_prev
        overrun = not toggled and step_s > self.period + OVERRUN_TOLERANCE_S
        self.overruns += int(overrun)
        self.last_state = state
        self.steps += 1
        reward = self._reward(state, obs)
        success = reward >= 1.0
        if toggled:
            reward -= self.task.gripper_penalty
        terminated = bool(success)
        truncated = (not terminated) and self.steps >= self.max_episode_steps
        self._active = not (terminated or truncated)
        info = {
            "success": bool(success), "overrun": overrun, "step_s": step_s, "fetch_s": fetch_s,
            "commanded_pose": target, "gripper_cmd": grip, "gripper_toggled": toggled, "steps": self.steps,
        }
        return obs, reward, terminated, truncated, info

    def _refuse(self, what: str) -> None:
        """Hold the measured pose, end the episode, raise NonFiniteActionError (never sends `what`)."""
        self.nonfinite_actions += 1
        self._active = False
        try:
            self.hold()
            held = "holding the measured pose"
        except RobotError as e:
            held = f"could not hold the pose ({e})"
        raise NonFiniteActionError(f"{what}: nothing sent; {held}")

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()
