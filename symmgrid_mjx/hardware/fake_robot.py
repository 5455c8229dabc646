"""A simulated FR3 behind SERL's franka_server HTTP API (spec/SERL_INTERFACE.md §1), for tests and demos.

Owns: `FakeRobot` (a CPU MuJoCo `mj_step` simulation of the task scene from `assets.compile_scene`,
stepped in real time at 5 ms in a background thread with the jitted JAX impedance controller of
`envs.controller` on every substep; a watchdog; simulated cameras via `mujoco.Renderer` in a render
thread) and the HTTP front end (`ThreadingHTTPServer`, every route POST, 127.0.0.1 by default,
optional `X-Symmgrid-Token`). Every request is validated; bad input gets a 4xx with a one-line
text reason, never a traceback or a 5xx.

Routes beyond SERL's: `/getimage` (body `{"camera": NAME, "width"?: W, "height"?: H}`, default the
`--image-size` square; answer: PNG bytes, `Content-Type: image/png`, the RGB image as the simulated
camera sees it), `/status` (JSON: watchdog, request counters, controller mode), and with `--debug`
`/debug_fault` (`{"route": R, "mode": "delay"|"nan"|"malformed"|"none", "seconds": S, "count": N}`).

Watchdog: after the first `/pose` following a reset event (`/update_param`, `/jointreset`,
`/clearerr`, `/startimp`, `/stopimp`), a gap of more than 0.5 s without `/pose` sets the target to
the measured pose (the arm holds) and counts a trip in `/status`.

    python -m symmgrid_mjx.hardware.fake_robot --task peg_insert [--host 127.0.0.1] [--port 5000]
        [--token T] [--image-size 128] [--debug]
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ:  # must precede `import mujoco`: EGL on GPU hosts, else OSMesa
    os.environ["MUJOCO_GL"] = "egl" if os.path.exists("/dev/nvidia0") else "osmesa"
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import argparse  # noqa: E402
import hmac  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import queue  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import urllib.parse  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable  # noqa: E402
from http import HTTPStatus  # noqa: E402
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from symmgrid_mjx.envs import assets  # noqa: E402
from symmgrid_mjx.hardware.client import TOKEN_HEADER, impedance_from_serl, impedance_to_serl  # noqa: E402
from symmgrid_mjx.robot import controller as ctl  # noqa: E402
from symmgrid_mjx.robot import (
    fr3,  # noqa: E402
    serl,  # noqa: E402
)

# Scenes with a CPU twin here: task -> (scene, tool, per-finger opening at reset). The peg is held in
# the closed hand (opening = peg radius, as envs/tasks/peg_insert.py's `finger_opening`).
SCENES: dict[str, tuple[str, str | None, float]] = {"peg_insert": ("peg_insert", "peg_insert_tool", 0.01)}
MAX_BODY = 64 * 1024
LINGER_S, LINGER_BYTES = 0.5, 4 * MAX_BODY  # lingering close after the reply (see _Server)
WORKSPACE_LOW = (-1.0, -1.0, -0.2)  # /pose targets outside this box (m, base frame) are refused
WORKSPACE_HIGH = (1.0, 1.0, 1.3)
JOINT_RESET_S = 1.0
DEBUG_MODES = ("delay", "nan", "malformed", "none")

_control = jax.jit(ctl.control, static_argnums=(0, 7))  # one compile per distinct ImpedanceParams
_quat_to_euler = jax.jit(serl.quat_to_euler_xyz)


@jax.jit
def _readout(q, dq, tcp_rot, flange_rot, f_sensor, t_sensor, hand_mg, com_local):
    """As envs/base.py: tcp quat (xyzw), J, vel = J dq, and the external wrench in the base frame."""
    jac = fr3.tcp_jacobian(q)
    mg = jnp.array([0.0, 0.0, -1.0]) * hand_mg
    com = flange_rot @ com_local
    force = -(flange_rot @ f_sensor) - mg
    torque = -(flange_rot @ t_sensor) - jnp.cross(com, mg)
    return serl.mat_to_quat_xyzw(tcp_rot), jac, jac @ dq, force, torque


class BadRequest(ValueError):
    """A client error: HTTP `code` with a one-line reason."""

    def __init__(self, reason: str, code: int = 400) -> None:
        super().__init__(reason)
        self.code = code


def _number(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise BadRequest(f"{what} must be a number")
    if not math.isfinite(v):
        raise BadRequest(f"{what} must be finite")
    return float(v)


class FakeRobot:
    """The simulated arm, controller, gripper, watchdog and cameras (thread-safe; see module doc)."""

    def __init__(self, task: str = "peg_insert", image_size: int = 128, watchdog_s: float = 0.5,
                 physics_dt: float = 0.005) -> None:
        if task not in SCENES:
            raise ValueError(f"task {task!r} has no simulated scene; allowed: {', '.join(sorted(SCENES))}")
        self.task = serl.get_task_params(task)
        scene, tool, self.finger_reset = SCENES[task]
        m = assets.compile_scene(scene, tool)
        m.opt.timestep = physics_dt
        self.m, self.d = m, mujoco.MjData(m)
        self.ids = assets.ModelIds.from_model(m)
        self.dt, self.image_size, self.watchdog_s = physics_dt, image_size, watchdog_s
        self.cameras = tuple(m.camera(i).name for i in range(m.ncam))
        self._hand_mg = np.float32(self.ids.hand_subtree_mass * np.linalg.norm(m.opt.gravity))
        self._com_local = np.asarray(self.ids.hand_subtree_com_local, np.float32)

        reset7 = np.asarray(serl.pose6_to_pose7(jnp.asarray(self.task.reset_pose, jnp.float32)))
        self.q_reset = fr3.ik_pose7(reset7)

        self.lock = threading.RLock()
        self.params = ctl.COMPLIANCE
        self.mode = "impedance"  # | "off" (stopimp) | "joint" (jointreset motion)
        self.finger_target = self.finger_reset
        self._set_joints(self.q_reset)
        self._hold_here()
        self._warm(self.params)  # compile the controller before the physics thread starts

        # Watchdog and counters (under self.lock).
        self.armed = False
        self.last_pose_t = 0.0
        self.trips = 0
        self.tripped = False
        self.counts: Counter[str] = Counter()
        self.status_codes: Counter[int] = Counter()
        self.lag_resets = 0
        self.sim_steps = 0
        self._joint_path: tuple[np.ndarray, np.ndarray, int, int] | None = None
        self.debug_faults: dict[str, dict[str, Any]] = {}

        self._stop = threading.Event()
        self._render_q: queue.Queue = queue.Queue()
        self._threads = [threading.Thread(target=self._physics_loop, name="physics", daemon=True),
                         threading.Thread(target=self._render_loop, name="render", daemon=True)]
        self.state()  # compile the readout before serving

    # ------------------------------------------------------------------ physics (hold self.lock)
    def _set_joints(self, q: np.ndarray) -> None:
        i = self.ids
        self.d.qpos[:] = self.m.qpos0
        self.d.qpos[i.arm_qpos] = q
        self.d.qpos[i.finger_qpos] = self.finger_target
        self.d.qvel[:] = 0.0
        self.d.ctrl[:] = 0.0
        self.d.ctrl[i.gripper_actuator] = self.finger_target
        mujoco.mj_forward(self.m, self.d)

    def measured_pose(self) -> np.ndarray:
        """TCP [xyz, xyzw] from the simulated site (NumPy; used for holds)."""
        i = self.ids
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, self.d.site_xmat[i.tcp_site])
        return np.concatenate([self.d.site_xpos[i.tcp_site], wxyz[1:], wxyz[:1]])

    def _hold_here(self) -> None:
        """Target = measured pose and a fresh controller state (as starting SERL's controller does)."""
        p = self.measured_pose().astype(np.float32)
        self.target = p
        self.cs = ctl.init_state(p[:3], p[3:])

    def _warm(self, params: ctl.ImpedanceParams) -> None:
        z7 = np.zeros(7, np.float32)
        t = self.target
        tau, _ = _control(params, self.cs, t[:3], t[3:], self.q_reset, z7, z7, self.dt, self.q_reset)
        jax.block_until_ready(tau)

    def _substep(self) -> None:
        i, d = self.ids, self.d
        q = d.qpos[i.arm_qpos].astype(np.float32)
        dq = d.qvel[i.arm_dof].astype(np.float32)
        bias = d.qfrc_bias[i.arm_dof]
        if self.mode == "joint" and self._joint_path is not None:  # kinematic joint-space move
            q0, q1, k, n = self._joint_path
            s = min(1.0, (k + 1) / n)
            s = s * s * (3 - 2 * s)
            d.qpos[i.arm_qpos] = q0 + s * (q1 - q0)
            d.qvel[:] = 0.0
            mujoco.mj_forward(self.m, d)
            self._joint_path = (q0, q1, k + 1, n) if k + 1 < n else None
            self.sim_steps += 1
            return
        if self.mode == "impedance":
            t = self.target
            tau, self.cs = _control(self.params, self.cs, t[:3], t[3:], q, dq, bias.astype(np.float32),
                                    self.dt, self.q_reset)
            d.ctrl[:7] = np.asarray(tau)
        else:  # impedance stopped: gravity-compensated and lightly damped, like the robot's own mode
            d.ctrl[:7] = bias - 2.0 * dq
        d.ctrl[i.gripper_actuator] = self.finger_target
        mujoco.mj_step(self.m, d)
        self.sim_steps += 1

    def _physics_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(min(next_t - now, 0.01))
                continue
            with self.lock:
                self._substep()
                if self.armed and now - self.last_pose_t > self.watchdog_s and self.mode == "impedance":
                    self.target = self.measured_pose().astype(np.float32)  # hold where it is
                    self.armed, self.tripped = False, True
                    self.trips += 1
            next_t += self.dt
            if time.monotonic() - next_t > 0.1:  # fell behind (CPU contention): drop the backlog
                next_t = time.monotonic()
                self.lag_resets += 1

    # ------------------------------------------------------------------ cameras
    def _render_loop(self) -> None:
        renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        snap = mujoco.MjData(self.m)
        try:
            while not self._stop.is_set():
                try:
                    job = self._render_q.get(timeout=0.1)
                except queue.Empty:
                    continue
                cam, w, h, box, done = job
                try:
                    if (w, h) not in renderers:
                        renderers[(w, h)] = mujoco.Renderer(self.m, h, w)
                    with self.lock:
                        mujoco.mj_copyData(snap, self.m, self.d)
                    r = renderers[(w, h)]
                    r.update_scene(snap, camera=cam)
                    box.append(r.render().copy())
                except Exception as e:  # noqa: BLE001 - reported to the requester as one line
                    box.append(e)
                done.set()
        finally:
            for r in renderers.values():
                r.close()

    def render(self, camera: str, width: int, height: int, timeout: float = 10.0) -> np.ndarray:
        box: list[Any] = []
        done = threading.Event()
        self._render_q.put((camera, width, height, box, done))
        if not done.wait(timeout):
            raise TimeoutError("render timed out")
        if isinstance(box[0], Exception):
            raise RuntimeError(f"render failed: {type(box[0]).__name__}: {box[0]}")
        return box[0]

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:  # incl. a running compile: killing it at exit aborts the process
            t.join(timeout=30.0 if t.name == "warm" else 2.0)

    def warm_in_background(self) -> None:
        """Compile the other SERL parameter sets off the request path."""
        def work() -> None:
            for p in (ctl.PRECISION, ctl.ImpedanceParams()):
                if self._stop.is_set():
                    return
                with self.lock:
                    cs, target = self.cs, self.target
                z7 = np.zeros(7, np.float32)
                _control(p, cs, target[:3], target[3:], self.q_reset, z7, z7, self.dt, self.q_reset)
        t = threading.Thread(target=work, name="warm", daemon=True)
        self._threads.append(t)
        t.start()

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        i = self.ids
        with self.lock:
            d = self.d
            q = d.qpos[i.arm_qpos].astype(np.float32)
            dq = d.qvel[i.arm_dof].astype(np.float32)
            tcp_pos = d.site_xpos[i.tcp_site].copy()
            tcp_rot = d.site_xmat[i.tcp_site].reshape(3, 3).astype(np.float32)
            fl_rot = d.site_xmat[i.flange_site].reshape(3, 3).astype(np.float32)
            f_s = d.sensordata[i.force_adr : i.force_adr + 3].astype(np.float32)
            t_s = d.sensordata[i.torque_adr : i.torque_adr + 3].astype(np.float32)
            grip = float(d.qpos[i.finger_qpos].sum() / (2 * fr3.FINGER_MAX))
        quat, jac, vel, force, torque = _readout(q, dq, tcp_rot, fl_rot, f_s, t_s, self._hand_mg,
                                                 self._com_local)
        return {
            "pose": [float(x) for x in tcp_pos.astype(np.float32)] + np.asarray(quat).tolist(),
            "vel": np.asarray(vel).tolist(),
            "force": np.asarray(force).tolist(),
            "torque": np.asarray(torque).tolist(),
            "q": q.tolist(),
            "dq": dq.tolist(),
            "jacobian": np.asarray(jac).tolist(),
            "gripper_pos": grip,
        }

    def status(self) -> dict[str, Any]:
        with self.lock:
            age = time.monotonic() - self.last_pose_t if self.last_pose_t else None
            return {
                "task": self.task.name,
                "mode": self.mode,
                "params": impedance_to_serl(self.params),
                "target": [float(x) for x in self.target],
                "watchdog": {"armed": self.armed, "tripped": self.tripped, "trips": self.trips,
                             "timeout_s": self.watchdog_s, "last_pose_age_s": age},
                "requests": dict(self.counts),
                "status_codes": {str(k): v for k, v in sorted(self.status_codes.items())},
                "sim_time_s": self.sim_steps * self.dt,
                "lag_resets": self.lag_resets,
                "cameras": list(self.cameras),
            }

    # ------------------------------------------------------------------ commands
    def set_pose(self, arr: Any) -> None:
        if not isinstance(arr, list) or len(arr) != 7:
            raise BadRequest('body must be {"arr": [x, y, z, qx, qy, qz, qw]} (7 numbers)')
        v = np.array([_number(x, "arr entries") for x in arr])
        if np.any(v[:3] < WORKSPACE_LOW) or np.any(v[:3] > WORKSPACE_HIGH):
            raise BadRequest(f"position {np.round(v[:3], 4).tolist()} outside the workspace "
                             f"{list(WORKSPACE_LOW)}..{list(WORKSPACE_HIGH)}", 422)
        n = float(np.linalg.norm(v[3:]))
        if not 0.5 < n < 2.0:
            raise BadRequest(f"quaternion norm {n:.3g} is not ~1", 422)
        v[3:] /= n
        with self.lock:
            self.target = v.astype(np.float32)
            self.last_pose_t = time.monotonic()
            self.armed = True
            self.tripped = False

    def reset_event(self) -> None:
        """A reset-phase request: the watchdog waits for the next episode's first /pose."""
        with self.lock:
            self.armed = False

    def set_gripper(self, opening: float) -> None:
        with self.lock:
            self.finger_target = float(np.clip(opening, 0.0, fr3.FINGER_MAX))

    def update_params(self, body: Any) -> None:
        if not isinstance(body, dict) or not body:
            raise BadRequest("body must be a non-empty JSON object of SERL controller parameters")
        with self.lock:
            base = self.params
        try:
            new = impedance_from_serl(body, base)
        except ValueError as e:
            raise BadRequest(str(e)) from None
        self._warm(new)  # compile outside the physics lock, then switch
        with self.lock:
            self.params = new
            self.armed = False

    def joint_reset(self, timeout: float = 10.0) -> None:
        with self.lock:
            q0 = self.d.qpos[self.ids.arm_qpos].copy()
            self._joint_path = (q0, self.q_reset.astype(np.float64), 0, int(JOINT_RESET_S / self.dt))
            self.mode, self.armed = "joint", False
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                if self._joint_path is None:
                    break
            time.sleep(0.01)
        with self.lock:
            if self._joint_path is not None:  # physics fell behind: finish the move at once
                self._joint_path = None
                self.d.qpos[self.ids.arm_qpos] = self.q_reset
                self.d.qvel[:] = 0.0
                mujoco.mj_forward(self.m, self.d)
            self._hold_here()
            self.mode = "impedance"

    def set_impedance(self, on: bool) -> None:
        with self.lock:
            if on and self.mode != "impedance":
                self._hold_here()
            self.mode = "impedance" if on else "off"
            self.armed = False


# ----------------------------------------------------------------------------------------------
# HTTP front end.

Reply = tuple[int, str, bytes]


def _text(s: str, code: int = 200) -> Reply:
    return code, "text/plain; charset=utf-8", (s + "\n").encode()


def _json(obj: Any) -> Reply:
    return 200, "application/json", json.dumps(obj).encode()


def _reject_constant(name: str) -> Any:
    raise BadRequest(f"non-finite number {name} in JSON")


def _routes(robot: FakeRobot, debug: bool) -> dict[str, Callable[[Any], Reply]]:
    def one(key: str, src: str | None = None) -> Callable[[Any], Reply]:
        return lambda _b: _json({key: robot.state()[src or key]})

    def getpos_euler(_b: Any) -> Reply:
        p = robot.state()["pose"]
        e = np.asarray(_quat_to_euler(jnp.asarray(p[3:], jnp.float32))).tolist()
        return _json({"pose": p[:3] + e})

    def pose(b: Any) -> Reply:
        if not isinstance(b, dict) or "arr" not in b:
            raise BadRequest('body must be {"arr": [x, y, z, qx, qy, qz, qw]}')
        robot.set_pose(b["arr"])
        return _text("Moved")

    def move_gripper(b: Any) -> Reply:
        v = b.get("gripper_pos") if isinstance(b, dict) else None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not 0 <= v <= 255:
            raise BadRequest('body must be {"gripper_pos": 0..255} (0 open, 255 closed)')
        robot.set_gripper(fr3.FINGER_MAX * (1.0 - float(v) / 255.0))
        return _text("Moved Gripper")

    def simple(fn: Callable[[], Any], text: str) -> Callable[[Any], Reply]:
        def run(_b: Any) -> Reply:
            fn()
            return _text(text)
        return run

    def clearerr() -> None:
        robot.reset_event()
        with robot.lock:
            robot.tripped = False

    def update_param(b: Any) -> Reply:
        robot.update_params(b)
        return _text("Updated compliance parameters")

    def getimage(b: Any) -> Reply:
        if not isinstance(b, dict) or not isinstance(b.get("camera"), str):
            raise BadRequest(f'body must be {{"camera": NAME}}; cameras: {", ".join(robot.cameras)}')
        cam = b["camera"]
        if cam not in robot.cameras:
            raise BadRequest(f"unknown camera {cam[:40]!r}; cameras: {', '.join(robot.cameras)}", 404)
        size = robot.image_size
        w, h = b.get("width", size), b.get("height", size)
        for v, hi, name in ((w, 640, "width"), (h, 480, "height")):
            if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= hi:
                raise BadRequest(f"{name} must be an integer in [8, {hi}]")
        try:
            rgb = robot.render(cam, w, h)
        except (RuntimeError, TimeoutError) as e:
            return _text(str(e), 503)
        ok, png = cv2.imencode(".png", rgb[..., ::-1])  # cv2 writes BGR input as an RGB PNG
        return 200, "image/png", png.tobytes()

    def debug_fault(b: Any) -> Reply:
        if not isinstance(b, dict) or not isinstance(b.get("route"), str) or b.get("mode") not in DEBUG_MODES:
            raise BadRequest(f'body must be {{"route": R, "mode": one of {list(DEBUG_MODES)}, ...}}')
        secs = _number(b.get("seconds", 0.0), "seconds")
        count = b.get("count", 1)
        bad_count = isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000
        if not 0 <= secs <= 10 or bad_count:
            raise BadRequest("seconds must be in [0, 10] and count an integer in [1, 1000]")
        with robot.lock:
            if b["mode"] == "none":
                robot.debug_faults.pop(b["route"], None)
            else:
                robot.debug_faults[b["route"]] = {"mode": b["mode"], "seconds": secs, "count": count}
        return _text("Fault set")

    routes: dict[str, Callable[[Any], Reply]] = {
        "getstate": lambda _b: _json(robot.state()),
        "getpos": one("pose"),
        "getpos_euler": getpos_euler,
        "getvel": one("vel"), "getforce": one("force"), "gettorque": one("torque"),
        "getq": one("q"), "getdq": one("dq"), "getjacobian": one("jacobian"),
        "get_gripper": one("gripper", "gripper_pos"),
        "pose": pose,
        "open_gripper": simple(lambda: robot.set_gripper(fr3.FINGER_MAX), "Opened"),
        "close_gripper": simple(lambda: robot.set_gripper(0.0), "Closed"),
        "move_gripper": move_gripper,
        "clearerr": simple(clearerr, "Clear"),
        "jointreset": simple(robot.joint_reset, "Reset"),
        "startimp": simple(lambda: robot.set_impedance(True), "Started impedance"),
        "stopimp": simple(lambda: robot.set_impedance(False), "Stopped impedance"),
        "update_param": update_param,
        "getimage": getimage,
        "status": lambda _b: _json(robot.status()),
    }
    if debug:
        routes["debug_fault"] = debug_fault
    return routes


class _Handler(BaseHTTPRequestHandler):
    server_version = "symmgrid-fake-robot/1"
    timeout = 5.0  # per-connection socket timeout: a stalled client cannot hold a thread for long
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - base-class signature
        pass  # quiet: status counters are in /status

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """The base class's errors (bad request line, unknown method, ...) as one-line 4xx text."""
        code = int(code)
        if code >= 500:  # 501 unsupported method, 505 HTTP version: the client's fault here
            code = 405 if code == 501 else 400
        self.close_connection = True
        self._reply(*_text(message or HTTPStatus(code).phrase, code))

    def _reply(self, code: int, ctype: str, body: bytes) -> None:
        self.server.robot.status_codes[code] += 1
        try:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(body)
        except OSError:
            self.close_connection = True

    def _not_post(self) -> None:
        self.close_connection = True
        self._reply(*_text("method not allowed: every route is POST", 405))

    do_GET = do_PUT = do_DELETE = do_PATCH = do_HEAD = do_OPTIONS = _not_post

    def do_POST(self) -> None:
        self.close_connection = True
        try:
            self._reply(*self._handle())
        except BadRequest as e:
            self._reply(*_text(str(e).splitlines()[0][:300], e.code))
        except (TimeoutError, ConnectionError):
            pass  # the client went away or stalled mid-body: nothing to answer
        except Exception as e:  # noqa: BLE001 - a server bug: one line, no traceback
            print(f"fake-robot: internal error on {self.path[:80]!r}: {type(e).__name__}: {e}",
                  file=sys.stderr, flush=True)
            self._reply(*_text(f"internal error: {type(e).__name__}", 500))

    def _handle(self) -> Reply:
        srv = self.server
        if srv.token is not None:
            got = self.headers.get(TOKEN_HEADER, "")
            if not hmac.compare_digest(got.encode("utf-8", "replace"), srv.token.encode()):
                raise BadRequest(f"missing or wrong {TOKEN_HEADER} header", 401)
        route = urllib.parse.urlsplit(self.path).path.strip("/")
        if self.headers.get("Transfer-Encoding"):
            raise BadRequest("chunked bodies are not supported; send Content-Length", 411)
        raw_len = self.headers.get("Content-Length", "0")
        if not raw_len.strip().isdigit():
            raise BadRequest(f"invalid Content-Length {raw_len[:20]!r}")
        n = int(raw_len)
        if n > MAX_BODY:
            raise BadRequest(f"body of {n} bytes exceeds {MAX_BODY}", 413)
        handler = srv.routes.get(route)
        if handler is None:
            raise BadRequest(f"unknown route /{route[:60]}", 404)
        data = self.rfile.read(n) if n else b""
        if len(data) < n:
            raise BadRequest(f"body truncated ({len(data)} of {n} bytes)")
        robot = srv.robot
        with robot.lock:
            robot.counts[route] += 1
        body: Any = None
        if data.strip():
            try:
                body = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
            except BadRequest:
                if route == "pose":
                    with robot.lock:
                        robot.counts["pose_nonfinite"] += 1
                raise
            except (ValueError, UnicodeDecodeError, RecursionError):
                raise BadRequest("body is not valid JSON") from None
        fault = self._take_fault(route)
        if fault is not None:
            if fault["mode"] == "delay":
                time.sleep(fault["seconds"])
            elif fault["mode"] == "malformed":
                return 200, "application/json", b'{"pose": [0.5, 0.1'
        code, ctype, payload = handler(body)
        if fault is not None and fault["mode"] == "nan" and route == "getstate":
            state = json.loads(payload)
            state["force"][0] = float("nan")
            payload = json.dumps(state).encode()  # emits NaN, as a buggy server would
        if route == "pose" and code == 200:
            with robot.lock:
                robot.counts["pose_accepted"] += 1
        return code, ctype, payload

    def _take_fault(self, route: str) -> dict[str, Any] | None:
        robot = self.server.robot
        with robot.lock:
            f = robot.debug_faults.get(route)
            if f is None:
                return None
            f["count"] -= 1
            if f["count"] <= 0:
                del robot.debug_faults[route]
            return dict(f)


class _Server(ThreadingHTTPServer):
    # server_close() joins request threads (each bounded by the 5 s socket timeout): a thread killed at
    # interpreter exit inside an XLA compile (e.g. /update_param) would abort the process.
    daemon_threads = False
    block_on_close = True
    request_queue_size = 64

    def __init__(self, addr: tuple[str, int], robot: FakeRobot, token: str | None, debug: bool) -> None:
        super().__init__(addr, _Handler)
        self.robot, self.token = robot, token
        self.routes = _routes(robot, debug)

    def shutdown_request(self, request: Any) -> None:
        """Lingering close: an early 4xx (405, 401, 413, ...) leaves the body unread, and closing a
        socket with unread input sends an RST that can destroy the reply before the client reads it.
        So half-close, then discard what the client still sends (bounded in bytes and time)."""
        try:
            request.shutdown(socket.SHUT_WR)
            request.settimeout(LINGER_S)
            deadline, left = time.monotonic() + LINGER_S, LINGER_BYTES
            while left > 0 and time.monotonic() < deadline and (chunk := request.recv(65536)):
                left -= len(chunk)
        except OSError:
            pass
        self.close_request(request)


def serve(robot: FakeRobot, host: str = "127.0.0.1", port: int = 5000, token: str | None = None,
          debug: bool = False) -> _Server:
    """Bind the HTTP server (port 0: any free port; see `.server_address`) for a started `robot`."""
    return _Server((host, port), robot, token, debug)


class _ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def main_fake_robot(argv: list[str] | None = None) -> int:
    ap = _ArgParser(prog="fake-robot", description="Simulated FR3 behind SERL's franka_server HTTP API.")
    ap.add_argument("--task", default="peg_insert", help=f"one of: {', '.join(sorted(SCENES))}")
    ap.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    ap.add_argument("--port", type=int, default=5000, help="TCP port (0: pick a free one)")
    ap.add_argument("--token", default=None, help=f"require this {TOKEN_HEADER} header")
    ap.add_argument("--image-size", type=int, default=128, help="default /getimage size (square)")
    ap.add_argument("--watchdog-s", type=float, default=0.5, help="hold the pose after this /pose gap")
    ap.add_argument("--debug", action="store_true", help="enable /debug_fault (fault injection, tests)")
    args = ap.parse_args(argv)
    if args.task not in SCENES:
        ap.error(f"--task {args.task!r} has no simulated scene; allowed: {', '.join(sorted(SCENES))}")
    if not 0 <= args.port <= 65535:
        ap.error(f"--port {args.port} invalid; allowed: 0..65535")
    if not 8 <= args.image_size <= 480:
        ap.error(f"--image-size {args.image_size} invalid; allowed: 8..480")
    if not 0.05 <= args.watchdog_s <= 60:
        ap.error(f"--watchdog-s {args.watchdog_s} invalid; allowed: 0.05..60")
    if args.token is not None and not args.token.isprintable():
        ap.error("--token must be printable")

    robot = FakeRobot(args.task, image_size=args.image_size, watchdog_s=args.watchdog_s)
    try:
        server = serve(robot, args.host, args.port, args.token, args.debug)
    except OSError as e:
        print(f"fake-robot: error: cannot bind {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
        return 1
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"fake-robot: warning: listening on {args.host}, not loopback only", file=sys.stderr)

    def _term(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    robot.start()
    robot.warm_in_background()
    host, port = server.server_address[:2]
    print(f"fake-robot ready on http://{host}:{port}/ task={args.task} "
          f"token={'on' if args.token else 'off'} debug={'on' if args.debug else 'off'}", flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        robot.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main_fake_robot())
