"""`RealFrankaEnv`: SERL's FR3 gym env over the franka_server protocol, matching the simulated task.

Owns the robot-side episode loop: the observation dict the policy sees (`state` (19,) float32 from
`serl.flat_state` relative to the pose measured at reset, one (128, 128, 3) uint8 RGB image per task
camera), the action semantics (`serl.commanded_pose` + safety box, `serl.gripper_command` with SERL's
binary gripper state), 10 Hz pacing of the whole loop (observation fetch and the caller's policy
included), SERL's requests (`/clearerr` before every `/pose`), SERL's reset (COMPLIANCE params, the
task's gripper state, PRECISION params, move to the randomised reset pose, COMPLIANCE, `/clearerr`), the
episode limit and the reward (`serl.pose_reward` for peg insertion). All pose math is `symmgrid_mjx.robot.serl`'s,
jitted once here; task configs are `serl.TASK_PARAMS`. A non-finite action is never sent: the env
holds the measured pose and raises `NonFiniteActionError`.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import jax
import numpy as np

from symmgrid_mjx.hardware.cameras import CameraSource, OpenCVCamera, RobotImageCamera, process_frame
from symmgrid_mjx.hardware.client import FrankaClient, RobotError, RobotState
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import serl

# SERL's wrapper math, jitted once per process (the TaskParams argument is static and hashable).
_flat_state = jax.jit(serl.flat_state)
_commanded_pose = jax.jit(serl.commanded_pose, static_argnums=2)
_gripper_command = jax.jit(serl.gripper_command, static_argnums=1)
_pose_reward = jax.jit(serl.pose_reward, static_argnums=1)
_pose6_to_pose7 = jax.jit(serl.pose6_to_pose7)

OVERRUN_TOLERANCE_S = 0.005  # a step period (observation to observation) longer than 1/hz + this overran
FETCH_HISTORY = 5  # the observation fetch is started the median of the last this many fetch times early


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
    """Angle (rad) between two unit xyzw quaternions."""
    return float(2.0 * np.arccos(np.clip(abs(np.dot(q1, q2)), 0.0, 1.0)))


class RealFrankaEnv(gym.Env):
    """SERL's FR3 env (wrappers GripperClose -> RelativeFrame -> Quat2Euler -> flatten) on a robot.

    `robot`: a FrankaClient or its URL. Cameras: `cameras` (name -> CameraSource) if given, else one
    `OpenCVCamera` per entry of `camera_ids` (name -> cv2 device id), else the robot server's
    `/getimage` route (our fake robot). `reward_fn(state) -> float` is required for tasks whose SERL
    reward is a learned classifier (cable routing, relocation); peg insertion uses the pose reward.
    `params` replaces the task's SERL parameters (same name; e.g. `gripper="robotiq"`); a gripper reading
    outside the configured gripper's range (`serl.check_gripper_reading`) is refused with a ValueError.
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
        reset_timeout_s: float = 5.0,
        reset_tolerance: tuple[float, float] = (0.002, 0.02),
        gripper_sleep_s: float = 0.6,
        joint_reset_period: int = 0,
        reward_fn: Callable[[RobotState], float] | None = None,
        token: str | None = None,
        compliance: ctl.ImpedanceParams = ctl.COMPLIANCE,
        precision: ctl.ImpedanceParams = ctl.PRECISION,
        params: serl.TaskParams | None = None,
    ) -> None:
        self.task = serl.get_task_params(task) if params is None else params
        if self.task.name != task:
            raise ValueError(f"params.name={self.task.name!r} is invalid; allowed: the task {task!r}")
        if hz <= 0 or image_size < 8:
            raise ValueError(f"hz={hz!r} must be > 0 and image_size={image_size!r} >= 8")
        if reward_fn is None and task != "peg_insert":
            raise ValueError(f"task {task!r} has a learned-classifier reward in SERL; pass reward_fn")
        self.client = robot if isinstance(robot, FrankaClient) else FrankaClient(robot, token=token)
        self.image_size = image_size
        self.period = 1.0 / hz
        self.max_episode_steps = max_episode_steps or self.task.max_episode_steps
        self.randomize_reset = randomize_reset
        self.reset_timeout_s = reset_timeout_s
        self.reset_tolerance = reset_tolerance
        self.gripper_sleep_s = gripper_sleep_s
        self.joint_reset_period = joint_reset_period
        self.reward_fn = reward_fn
        self.compliance, self.precision = compliance, precision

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
        for cam in self.cameras.values():
            process_frame(cam.read(), self.image_size)
        s = self.last_state
        _flat_state(_f32(s.pose), _f32(s.vel), _f32(s.force), _f32(s.torque), _f32(s.gripper_pos),
                    _f32(s.pose))
        a = np.zeros(self.task.action_dim, np.float32)
        _commanded_pose(a, _f32(s.pose), self.task)
        _gripper_command(a, self.task)
        _pose_reward(_f32(s.pose), self.task)
        _pose6_to_pose7(_f32(self.task.reset_pose))

    def _sample_reset_pose6(self) -> np.ndarray:
        """As the sim's `Env._sample_reset_pose6`: xy +-random_xy, rz +-random_rz, relocation tray."""
        p = self.task
        pose = np.asarray(p.reset_pose, np.float64)
        if not self.randomize_reset:
            return pose
        rng = self.np_random
        pose[:2] += rng.uniform(-p.random_xy, p.random_xy, 2)
        pose[5] += rng.uniform(-p.random_rz, p.random_rz)
        if len(p.reset_y_offsets) > 1:
            offs = p.reset_y_offsets
            pose[1] += offs[int(rng.integers(len(offs)))] - offs[0]
        return pose

    def _sleep_until(self, t_end: float) -> bool:
        """Sleep to `t_end` (monotonic); False if it had already passed (an overrun)."""
        left = t_end - time.monotonic()
        if left > 0:
            time.sleep(left)
            return True
        return False

    def _send_pose(self, pose7: np.ndarray) -> None:
        """SERL's `_send_pos_command` (franka_env.py): `/clearerr`, then `/pose`, every time (this is how
        SERL recovers from a reflex stop mid-episode)."""
        self.client.clear_error()
        self.client.send_pose(pose7)

    def _gripper(self, cmd: int) -> bool:
        """SERL's binary `_send_gripper_command` (franka_env.py): `cmd` < 0 closes only if the last command
        left the gripper open, > 0 opens only if closed; after a command it blocks `gripper_sleep_s`
        (SERL: 0.6 s). True if a command was sent."""
        if cmd < 0 and not self.gripper_closed:
            self.client.close_gripper()
        elif cmd > 0 and self.gripper_closed:
            self.client.open_gripper()
        else:
            return False
        self.gripper_closed = cmd < 0
        time.sleep(self.gripper_sleep_s)
        return True

    def _fetched(self, t_start: float) -> float:
        """Book an observation fetch begun at `t_start` (monotonic) and just completed; its duration, s."""
        self._t_obs = time.monotonic()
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
            obs[name] = process_frame(cam.read(), self.image_size)
        return obs

    def _reward(self, state: RobotState) -> float:
        if self.reward_fn is not None:
            return float(self.reward_fn(state))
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
        super().reset(seed=seed)
        c = self.client
        c.update_param(self.compliance)  # FrankaEnv.reset: COMPLIANCE_PARAM first
        # go_to_rest: peg/cable close on the held object (_send_gripper_command(-1)), bin opens (+1);
        # SERL's binary state makes it a no-op once the gripper is where the task wants it.
        self._gripper(-1 if self.task.gripper_closed else 1)
        c.update_param(self.precision)  # FrankaEnv.go_to_rest: PRECISION_PARAM, then the joint reset
        if self.joint_reset_period and self.episodes % self.joint_reset_period == 0:
            c.joint_reset()
        target6 = self._sample_reset_pose6()
        target7 = np.asarray(_pose6_to_pose7(_f32(target6)), np.float64)
        deadline = time.monotonic() + self.reset_timeout_s
        settled, converged = 0, False
        while time.monotonic() < deadline:
            t0 = time.monotonic()
            self._send_pose(target7)
            self._sleep_until(t0 + self.period)
            st = c.get_state()
            pos_err = float(np.linalg.norm(st.pose[:3] - target7[:3]))
            rot_err = _rot_angle(st.pose[3:], target7[3:])
            ok = pos_err < self.reset_tolerance[0] and rot_err < self.reset_tolerance[1]
            settled = settled + 1 if ok else 0
            if settled >= 3:
                converged = True
                break
        c.update_param(self.compliance)  # go_to_rest ends in COMPLIANCE_PARAM
        c.clear_error()  # FrankaEnv.reset: self._recover()
        t_fetch = time.monotonic()
        state = c.get_state()
        serl.check_gripper_reading(state.gripper_pos, self.task.gripper)
        self.reset_pose7 = state.pose.copy()  # RelativeFrame origin: the pose measured at reset
        obs = self._observe(state)
        self._fetched(t_fetch)
        self.last_state = state
        self.steps = 0
        self.episodes += 1
        self._active = True
        info = {"reset_target_pose": target7, "reset_pose": self.reset_pose7, "reset_converged": converged}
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
        t0 = time.monotonic()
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

        t_fetch = time.monotonic()
        state = self.client.get_state()
        obs = self._observe(state)
        fetch_s = self._fetched(t_fetch)
        if not toggled and self._sleep_until(t_prev + self.period):  # a fetch faster than estimated
            self._t_obs = time.monotonic()  # never faster than 1/hz
        step_s = self._t_obs - t_prev
        overrun = not toggled and step_s > self.period + OVERRUN_TOLERANCE_S
        self.overruns += int(overrun)
        self.last_state = state
        self.steps += 1
        reward = self._reward(state)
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
