"""`RealFrankaEnv`: SERL's FR3 gym env over the franka_server protocol, matching the simulated task.

Owns the robot-side episode loop: the observation dict the policy sees (`state` (19,) float32 from
`serl.flat_state` relative to the pose measured at reset, one (128, 128, 3) uint8 RGB image per task
camera), the action semantics (`serl.commanded_pose` + safety box, `serl.gripper_command`), 10 Hz
pacing, SERL's reset (PRECISION params, move to the randomised reset pose, COMPLIANCE), the episode
limit and the reward (`serl.pose_reward` for peg insertion). All pose math is `symmgrid_mjx.robot.serl`'s,
jitted once here; task configs are `serl.TASK_PARAMS`. A non-finite action is never sent: the env
holds the measured pose and raises `NonFiniteActionError`.
"""

from __future__ import annotations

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

GRIPPER_OPEN_THRESHOLD = 0.85  # SERL: close only if the reading is above, open only if below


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
    ) -> None:
        self.task = serl.get_task_params(task)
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
        self.reset_pose7: np.ndarray | None = None
        self.episodes = 0
        self.steps = 0
        self.overruns = 0
        self.nonfinite_actions = 0
        self._active = False
        self._warm_up()

    # ------------------------------------------------------------------ helpers
    def spec_dict(self) -> dict[str, Any]:
        return env_spec_dict(self.task.name, self.image_size)

    def _warm_up(self) -> None:
        """Compile the jitted SERL functions now, not inside the first 100 ms step."""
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
        self.client.send_pose(state.pose)
        self.last_state = state
        return state.pose

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        c = self.client
        c.clear_error()
        if self.joint_reset_period and self.episodes % self.joint_reset_period == 0:
            c.joint_reset()
        c.update_param(self.precision)
        target6 = self._sample_reset_pose6()
        target7 = np.asarray(_pose6_to_pose7(_f32(target6)), np.float64)
        deadline = time.monotonic() + self.reset_timeout_s
        settled, converged = 0, False
        while time.monotonic() < deadline:  # keep commanding (feeds the server's watchdog)
            t0 = time.monotonic()
            c.send_pose(target7)
            self._sleep_until(t0 + self.period)
            st = c.get_state()
            pos_err = float(np.linalg.norm(st.pose[:3] - target7[:3]))
            rot_err = _rot_angle(st.pose[3:], target7[3:])
            ok = pos_err < self.reset_tolerance[0] and rot_err < self.reset_tolerance[1]
            settled = settled + 1 if ok else 0
            if settled >= 3:
                converged = True
                break
        c.update_param(self.compliance)
        state = c.get_state()
        self.reset_pose7 = state.pose.copy()  # RelativeFrame origin: the pose measured at reset
        self.last_state = state
        self.steps = 0
        self.episodes += 1
        self._active = True
        obs = self._observe(state)
        info = {"reset_target_pose": target7, "reset_pose": self.reset_pose7, "reset_converged": converged}
        return obs, info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if not self._active:
            raise RuntimeError("RealFrankaEnv.step called before reset() or after the episode ended")
        t0 = time.monotonic()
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
        self.client.send_pose(target)

        grip = int(_gripper_command(a32, self.task))
        toggled = False
        if grip < 0 and cur.gripper_pos > GRIPPER_OPEN_THRESHOLD:
            self.client.close_gripper()
            toggled = True
        elif grip > 0 and cur.gripper_pos < GRIPPER_OPEN_THRESHOLD:
            self.client.open_gripper()
            toggled = True
        if toggled:  # SERL blocks ~0.6 s for the fingers; keep commanding the pose meanwhile
            t_end = time.monotonic() + self.gripper_sleep_s
            while time.monotonic() < t_end:
                self._sleep_until(min(t_end, time.monotonic() + self.period))
                self.client.send_pose(target)
            overrun = False
        else:
            overrun = not self._sleep_until(t0 + self.period)
        self.overruns += int(overrun)

        state = self.client.get_state()
        self.last_state = state
        self.steps += 1
        reward = self._reward(state)
        success = reward >= 1.0
        if toggled:
            reward -= self.task.gripper_penalty
        obs = self._observe(state)
        terminated = bool(success)
        truncated = (not terminated) and self.steps >= self.max_episode_steps
        self._active = not (terminated or truncated)
        info = {
            "success": bool(success), "overrun": overrun, "step_s": time.monotonic() - t0,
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
