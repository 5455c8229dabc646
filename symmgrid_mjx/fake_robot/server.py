"""The fake robot's HTTP front end: SERL's franka_server API (spec/SERL_INTERFACE.md §1) over a `FakeRobot`.

Owns `FakeRobotServer` (a `ThreadingHTTPServer`: one thread per request, every route POST, 127.0.0.1
by default, optional `X-Symmgrid-Token`), the routes, request counters and fault injection. Every
request is validated; bad input gets a 4xx with a one-line text reason, never a traceback or a 5xx.
The routes call `FakeRobot`'s thread-safe methods; the only jitted code here is `/getpos_euler`'s
quaternion -> Euler conversion.

Routes beyond SERL's: `/getimage` (body `{"camera": NAME, "width"?: W, "height"?: H}`, default the
`--image-size` square; answer: PNG bytes, `Content-Type: image/png`, the RGB image `mjx.render` draws of
the simulated camera, at the env's image size the training image itself: `FakeRobot.render`), `/status`
(JSON: controller mode and target, request counters), `/request_log` (body
`{"since"?: I}`; JSON `{"next": N, "entries": [{"i", "t", "route", "code", "body"}, ...]}`: every request
but `/request_log` itself, oldest first, the last `LOG_LEN`; `t` is the server's `time.monotonic()`,
`body` the parsed JSON body when it was at most `LOG_BODY_BYTES`, else null), and with `debug`
`/debug_fault` (`{"route": R, "mode": "delay"|"nan"|"malformed"|"none", "seconds": S, "count": N}`:
the next N requests to R are delayed by S seconds, get a NaN force (`/getstate`) or a truncated JSON
answer; "none" clears R's fault).
"""

from __future__ import annotations

import hmac
import json
import socket
import sys
import threading
import time
import urllib.parse
from collections import Counter, deque
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx.fake_robot.sim import BadRequest, FakeRobot, finite_number
from symmgrid_mjx.hardware.client import TOKEN_HEADER
from symmgrid_mjx.robot import fr3, serl
from symmgrid_mjx.robot.update_param import json_float, show_value

MAX_BODY = 64 * 1024
LOG_LEN, LOG_BODY_BYTES = 20000, 4096  # request log: entries kept, largest body kept in an entry
LINGER_S, LINGER_BYTES = 0.5, 4 * MAX_BODY  # lingering close after the reply (see FakeRobotServer)
DEBUG_MODES = ("delay", "nan", "malformed", "none")

_quat_to_euler = jax.jit(serl.quat_to_euler_xyz)

Reply = tuple[int, str, bytes]


def _text(s: str, code: int = 200) -> Reply:
    return code, "text/plain; charset=utf-8", (s + "\n").encode()


def _json(obj: Any) -> Reply:
    return 200, "application/json", json.dumps(obj).encode()


def _reject_constant(name: str) -> Any:
    raise BadRequest(f"non-finite number {name} in JSON")


def _routes(srv: FakeRobotServer, debug: bool) -> dict[str, Callable[[Any], Reply]]:
    robot = srv.robot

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

    gripper = robot.task.gripper
    # What /move_gripper's 0..255 means for the configured gripper (serl.gripper_command_width).
    move_units = "0 closed .. 255 = 0.1 m open" if gripper == "franka" else "0 open .. 255 closed"

    def move_gripper(b: Any) -> Reply:
        if not isinstance(b, dict) or "gripper_pos" not in b:
            raise BadRequest(f'body must be {{"gripper_pos": N}} ({move_units}; clipped to 0..255)')
        v = b["gripper_pos"]
        f = json_float(v)
        if f is None:
            raise BadRequest(f"gripper_pos={show_value(v)} is not a finite number; allowed: a number, "
                             f"clipped to 0..255 ({move_units})")
        pos = max(0, min(255, int(f)))  # franka_server.py: np.clip(int(gripper_pos["gripper_pos"]), 0, 255)
        robot.set_gripper(serl.gripper_command_width(pos, gripper, 2 * fr3.FINGER_MAX) / 2)  # per finger
        return _text("Moved Gripper")

    def simple(fn: Callable[[], Any], text: str) -> Callable[[Any], Reply]:
        def run(_b: Any) -> Reply:
            fn()
            return _text(text)
        return run

    def update_param(b: Any) -> Reply:
        robot.update_params(b)
        return _text("Updated compliance parameters")

    def request_log(b: Any) -> Reply:
        since = 0 if b is None else b.get("since", 0) if isinstance(b, dict) else b
        if isinstance(since, bool) or not isinstance(since, int) or since < 0:
            raise BadRequest(f"since={show_value(since)} invalid; allowed: an integer >= 0")
        return _json(srv.log_since(since))

    def getimage(b: Any) -> Reply:
        if not isinstance(b, dict) or not isinstance(b.get("camera"), str):
            raise BadRequest(f'body must be {{"camera": NAME}}; cameras: {", ".join(robot.cameras)}')
        cam = b["camera"]
        if cam not in robot.cameras:
            raise BadRequest(f"unknown camera {cam[:40]!r}; cameras: {', '.join(robot.cameras)}", 404)
        size = robot.image_size
        try:
            rgb = robot.render(cam, b.get("width", size), b.get("height", size))
        except ValueError as e:  # a size out of range
            raise BadRequest(str(e)) from None
        ok, png = cv2.imencode(".png", rgb[..., ::-1])  # cv2 writes BGR input as an RGB PNG
        return 200, "image/png", png.tobytes()

    def debug_fault(b: Any) -> Reply:
        if not isinstance(b, dict) or not isinstance(b.get("route"), str) or b.get("mode") not in DEBUG_MODES:
            raise BadRequest(f'body must be {{"route": R, "mode": one of {list(DEBUG_MODES)}, ...}}')
        secs = finite_number(b.get("seconds", 0.0), "seconds")
        count = b.get("count", 1)
        bad_count = isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000
        if not 0 <= secs <= 10 or bad_count:
            raise BadRequest(f"seconds={show_value(secs)}, count={show_value(count)} invalid; allowed: seconds in "
                             "[0, 10], count an integer in [1, 1000]")
        srv.set_fault(b["route"], None if b["mode"] == "none" else {"mode": b["mode"], "seconds": secs,
                                                                     "count": count})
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
        "close_gripper": simple(lambda: robot.set_gripper(0.0), "Closed"),  # stops on a held tool
        "move_gripper": move_gripper,
        # SERL's Franka-hand gripper server does nothing on these (gripper_server.py's base class); the
        # Robotiq server (re)activates the gripper. Ours is the Franka hand: accepted, no effect.
        "activate_gripper": simple(lambda: None, "Activated"),
        "reset_gripper": simple(lambda: None, "Reset"),
        "clearerr": simple(robot.clear_error, "Clear"),
        "jointreset": simple(robot.joint_reset, "Reset Joint"),
        "startimp": simple(lambda: robot.set_impedance(True), "Started impedance"),
        "stopimp": simple(lambda: robot.set_impedance(False), "Stopped impedance"),
        "update_param": update_param,
        "getimage": getimage,
        "status": lambda _b: _json(robot.status() | srv.request_stats()),
        "request_log": request_log,
    }
    if debug:
        routes["debug_fault"] = debug_fault
    return routes


class _Handler(BaseHTTPRequestHandler):
    server_version = "symmgrid-fake-robot/1"
    timeout = 5.0  # per-connection socket timeout: a stalled client cannot hold a thread for long
    server: FakeRobotServer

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
        self.server.count_status(code)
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
        self._route: str | None = None
        self._log_body: Any = None
        try:
            reply = self._handle()
        except BadRequest as e:
            reply = _text(str(e).splitlines()[0][:500], e.code)
        except (TimeoutError, ConnectionError):
            return  # the client went away or stalled mid-body: nothing to answer
        except Exception as e:  # noqa: BLE001 - a server bug: one line, no traceback
            print(f"fake-robot: internal error on {self.path[:80]!r}: {type(e).__name__}: {e}",
                  file=sys.stderr, flush=True)
            reply = _text(f"internal error: {type(e).__name__}", 500)
        if self._route is not None and self._route != "request_log":
            self.server.log_request_entry(self._route, reply[0], self._log_body)  # logged before the answer
        self._reply(*reply)

    def _handle(self) -> Reply:
        srv = self.server
        route = urllib.parse.urlsplit(self.path).path.strip("/")
        self._route = route[:80]
        if srv.token is not None:
            got = self.headers.get(TOKEN_HEADER, "")
            if not hmac.compare_digest(got.encode("utf-8", "replace"), srv.token.encode()):
                raise BadRequest(f"missing or wrong {TOKEN_HEADER} header", 401)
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
        srv.count_request(route)
        body: Any = None
        if data.strip():
            try:
                body = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
            except BadRequest:
                if route == "pose":
                    srv.count_request("pose_nonfinite")
                raise
            except (ValueError, UnicodeDecodeError, RecursionError):
                raise BadRequest("body is not valid JSON") from None
            if len(data) <= LOG_BODY_BYTES:
                try:
                    json.dumps(body)  # kept only if `/request_log` can send it back
                    self._log_body = body
                except (ValueError, RecursionError):
                    pass
        fault = srv.take_fault(route)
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
            srv.count_request("pose_accepted")
        return code, ctype, payload


class FakeRobotServer(ThreadingHTTPServer):
    """The HTTP server of a started `FakeRobot` (see the module doc); `serve()` builds one."""

    # server_close() joins request threads (each bounded by the 5 s socket timeout): a thread killed at
    # interpreter exit inside an XLA compile (e.g. /update_param) would abort the process.
    daemon_threads = False
    block_on_close = True
    request_queue_size = 64

    def __init__(self, addr: tuple[str, int], robot: FakeRobot, token: str | None, debug: bool) -> None:
        super().__init__(addr, _Handler)
        self.robot, self.token = robot, token
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._status_codes: Counter[int] = Counter()
        self._faults: dict[str, dict[str, Any]] = {}
        self._log: deque[dict[str, Any]] = deque(maxlen=LOG_LEN)
        self._log_next = 0
        self.routes = _routes(self, debug)

    def log_request_entry(self, route: str, code: int, body: Any) -> None:
        with self._lock:
            self._log.append({"i": self._log_next, "t": time.monotonic(), "route": route, "code": code,
                              "body": body})
            self._log_next += 1

    def log_since(self, since: int) -> dict[str, Any]:
        """`/request_log`'s answer: the kept entries numbered `since` or later, and the next number."""
        with self._lock:
            return {"next": self._log_next, "entries": [e for e in self._log if e["i"] >= since]}

    def count_request(self, route: str) -> None:
        with self._lock:
            self._counts[route] += 1

    def count_status(self, code: int) -> None:
        with self._lock:
            self._status_codes[code] += 1

    def request_stats(self) -> dict[str, Any]:
        """`/status`'s `requests` (per route, plus `pose_accepted`/`pose_nonfinite`) and `status_codes`."""
        with self._lock:
            return {"requests": dict(self._counts),
                    "status_codes": {str(k): v for k, v in sorted(self._status_codes.items())}}

    def set_fault(self, route: str, fault: dict[str, Any] | None) -> None:
        with self._lock:
            if fault is None:
                self._faults.pop(route, None)
            else:
                self._faults[route] = dict(fault)

    def take_fault(self, route: str) -> dict[str, Any] | None:
        """The fault armed for `route`, if any, counting this request against it."""
        with self._lock:
            f = self._faults.get(route)
            if f is None:
                return None
            f["count"] -= 1
            if f["count"] <= 0:
                del self._faults[route]
            return dict(f)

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
          debug: bool = False) -> FakeRobotServer:
    """Bind the HTTP server (port 0: any free port; see `.server_address`) for a started `robot`;
    run it with `.serve_forever()`, end with `.shutdown()` (from another thread) and `.server_close()`."""
    return FakeRobotServer((host, port), robot, token, debug)
