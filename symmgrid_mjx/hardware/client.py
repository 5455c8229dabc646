"""HTTP client for SERL's franka_server protocol (spec/SERL_INTERFACE.md §1): the stdlib and NumPy only.

Owns: `FrankaClient` (one method per route the env needs, plus our fake server's `/getimage`, `/status`
and `/request_log`), `RobotState` (a validated `/getstate` reading), `RobotError` (one line naming the
route and the cause). SERL's `/update_param` names, their mapping to `robot.controller.ImpedanceParams` and
the real controller's allowed ranges are `robot.update_param`'s (JAX-free, as is this module).
Blocking calls in the caller's thread. Reads are retried a bounded number of times with exponential
backoff; commands (`/pose`, gripper, resets, parameters) are never retried, and nothing non-finite is
ever sent.
"""

from __future__ import annotations

import dataclasses
import http.client
import json
import math
import time
import urllib.parse
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from symmgrid_mjx.robot.update_param import check_serl_params, impedance_to_serl

if TYPE_CHECKING:  # annotations only: robot.controller imports JAX
    from symmgrid_mjx.robot import controller as ctl

TOKEN_HEADER = "X-Symmgrid-Token"
READ_ROUTES = frozenset({
    "getstate", "getpos", "getpos_euler", "getvel", "getforce", "gettorque", "getq", "getdq",
    "getjacobian", "get_gripper", "getimage", "status", "request_log",
})
TOKEN_ENV = "SYMMGRID_ROBOT_TOKEN"  # environment variable read by deploy and fake-robot when --token is not given
STATE_SHAPES: Mapping[str, tuple[int, ...]] = {
    "pose": (7,), "vel": (6,), "force": (3,), "torque": (3,), "q": (7,), "dq": (7,), "jacobian": (6, 7),
}


URL_FORM = "http://HOST:PORT/ or https://HOST:PORT/ (PORT 1..65535, default 80/443; optional /PREFIX/)"


def parse_robot_url(url: str) -> tuple[str, str, int, str]:
    """(scheme, host, port, path prefix ending in "/") of a robot server URL; ValueError naming the fault
    (a short phrase; see `URL_FORM` for what is allowed)."""
    if not isinstance(url, str) or not url or not url.isprintable() or any(c.isspace() for c in url):
        raise ValueError("empty, or has spaces or control characters")
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https"):
        raise ValueError(f"scheme {parts.scheme!r}" if parts.scheme else "no http:// or https:// scheme")
    if not parts.hostname:
        raise ValueError("no host")
    try:
        port = parts.port
    except ValueError:  # not a number, or outside 0..65535
        port = -1
    if port is not None and not 1 <= port <= 65535:
        raise ValueError(f"port {parts.netloc.rpartition(':')[2]!r}")
    if parts.query or parts.fragment or parts.username is not None:
        raise ValueError("has a query, fragment or user name")
    default = 443 if parts.scheme == "https" else 80
    return parts.scheme, parts.hostname, port or default, parts.path.rstrip("/") + "/"


class RobotError(RuntimeError):
    """A failed robot request; `str()` is one line: `robot URL /route: cause`."""

    def __init__(self, url: str, route: str, cause: str) -> None:
        self.url, self.route, self.cause = url, route, cause
        super().__init__(f"robot {url} /{route}: {cause}")


@dataclasses.dataclass(frozen=True)
class RobotState:
    """One `/getstate` reading (base frame; quaternion xyzw), validated for shape and finiteness."""

    pose: np.ndarray  # (7,)
    vel: np.ndarray  # (6,) = J dq
    force: np.ndarray  # (3,)
    torque: np.ndarray  # (3,)
    q: np.ndarray  # (7,)
    dq: np.ndarray  # (7,)
    jacobian: np.ndarray  # (6, 7)
    gripper_pos: float

    def to_json(self) -> dict[str, Any]:
        d = {k: getattr(self, k).tolist() for k in STATE_SHAPES}
        return d | {"gripper_pos": float(self.gripper_pos)}


def _finite_array(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    """`value` as a float64 array of `shape` with only finite entries, else ValueError (one line)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} is not numeric") from None
    if arr.shape != shape:
        raise ValueError(f"{what} has shape {list(arr.shape)}, expected {list(shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} has non-finite values")
    return arr


def parse_state(payload: Any) -> RobotState:
    """Validate a decoded `/getstate` JSON object (ValueError with a one-line reason)."""
    if not isinstance(payload, dict):
        raise ValueError(f"expected a JSON object, got {type(payload).__name__}")
    missing = [k for k in (*STATE_SHAPES, "gripper_pos") if k not in payload]
    if missing:
        raise ValueError(f"missing keys {missing}")
    arrs = {k: _finite_array(payload[k], s, k) for k, s in STATE_SHAPES.items()}
    g = np.asarray(payload["gripper_pos"], dtype=object).reshape(-1)
    if g.size != 1 or isinstance(g[0], bool) or not isinstance(g[0], int | float):
        raise ValueError("gripper_pos is not a scalar number")
    if not math.isfinite(float(g[0])):
        raise ValueError("gripper_pos is non-finite")
    norm = float(np.linalg.norm(arrs["pose"][3:]))
    if not 0.9 < norm < 1.1:
        raise ValueError(f"pose quaternion has norm {norm:.3g}, expected 1")
    arrs["pose"][3:] /= norm
    return RobotState(gripper_pos=float(g[0]), **arrs)


class FrankaClient:
    """SERL franka_server client. `url` like `http://127.0.0.1:5000/`; every route is POST.

    `timeout`: seconds per request (connect + response); `retries`: extra attempts for reads, spaced
    `backoff * 2**i` s. `/jointreset` gets `slow_timeout` (it blocks on the robot for up to ~30 s).
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:5000/",
        token: str | None = None,
        timeout: float = 1.0,
        retries: int = 2,
        backoff: float = 0.05,
        slow_timeout: float = 35.0,
    ) -> None:
        try:
            self.scheme, self.host, self.port, self.prefix = parse_robot_url(url)
        except ValueError as e:
            raise ValueError(f"robot URL {url!r} is invalid ({e}); allowed: {URL_FORM}") from None
        if timeout <= 0 or slow_timeout <= 0 or retries < 0 or backoff < 0:
            raise ValueError("timeout/slow_timeout must be > 0, retries and backoff >= 0")
        self.url = url if url.endswith("/") else url + "/"
        self.token = token
        self.timeout, self.retries, self.backoff, self.slow_timeout = timeout, retries, backoff, slow_timeout
        self.requests_sent = 0

    # ------------------------------------------------------------------ transport
    def _once(self, route: str, body: bytes | None, timeout: float) -> tuple[int, str, bytes]:
        conn_cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
        conn = conn_cls(self.host, self.port, timeout=timeout)
        headers = {"Content-Type": "application/json", "Connection": "close"}
        if self.token is not None:
            headers[TOKEN_HEADER] = self.token
        try:
            self.requests_sent += 1
            conn.request("POST", self.prefix + route, body=body or b"", headers=headers)
            resp = conn.getresponse()
            data = resp.read()
            return resp.status, resp.getheader("Content-Type", ""), data
        finally:
            conn.close()

    def request(
        self, route: str, payload: Mapping[str, Any] | None = None, timeout: float | None = None
    ) -> tuple[str, bytes]:
        """POST `route`; (content type, body) of a 200 answer, else RobotError. Reads are retried."""
        body = None
        if payload is not None:
            try:
                body = json.dumps(payload, allow_nan=False).encode()
            except (TypeError, ValueError) as e:  # non-finite or unserialisable: never sent
                raise RobotError(self.url, route, f"refusing to send an invalid body ({e})") from None
        attempts = 1 + (self.retries if route in READ_ROUTES else 0)
        timeout = timeout if timeout is not None else self.timeout
        cause = "no attempt"
        for i in range(attempts):
            if i:
                time.sleep(self.backoff * 2 ** (i - 1))
            try:
                status, ctype, data = self._once(route, body, timeout)
            except TimeoutError:  # socket.timeout is an alias
                cause = f"timed out after {timeout:g} s"
                continue
            except ConnectionRefusedError:
                cause = "connection refused (is the robot server running?)"
                continue
            except (OSError, http.client.HTTPException) as e:
                cause = f"{type(e).__name__}: {e}".strip().rstrip(":")
                continue
            if status == 200:
                return ctype, data
            text = data.decode("utf-8", "replace").strip().splitlines()
            cause = f"HTTP {status}: {text[0][:200] if text else '(no body)'}"
            if status < 500:  # the request itself is wrong: retrying will not help
                break
        tries = f" (after {attempts} attempts)" if attempts > 1 else ""
        raise RobotError(self.url, route, cause + tries)

    def _json(self, route: str, payload: Mapping[str, Any] | None = None) -> Any:
        _, data = self.request(route, payload)
        try:
            return json.loads(data)
        except (ValueError, UnicodeDecodeError):
            raise RobotError(self.url, route, f"malformed JSON response {data[:60]!r}") from None

    def _command(self, route: str, payload: Mapping[str, Any] | None = None,
                 timeout: float | None = None) -> str:
        _, data = self.request(route, payload, timeout)
        return data.decode("utf-8", "replace").strip()

    # ------------------------------------------------------------------ reads
    def get_state(self) -> RobotState:
        payload = self._json("getstate")
        try:
            return parse_state(payload)
        except ValueError as e:
            raise RobotError(self.url, "getstate", f"invalid state: {e}") from None

    def get_pose(self) -> np.ndarray:
        try:
            return _finite_array(self._json("getpos").get("pose"), (7,), "pose")
        except (ValueError, AttributeError) as e:
            raise RobotError(self.url, "getpos", f"invalid response: {e}") from None

    def get_gripper(self) -> float:
        payload = self._json("get_gripper")
        try:
            return float(_finite_array(payload.get("gripper"), (), "gripper"))
        except (ValueError, AttributeError) as e:
            raise RobotError(self.url, "get_gripper", f"invalid response: {e}") from None

    def get_image(self, camera: str) -> np.ndarray:
        """Our fake server's camera: a (H, W, 3) uint8 BGR frame (as cv2.VideoCapture gives it)."""
        import cv2

        ctype, data = self.request("getimage", {"camera": camera})
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if "png" in ctype else None
        if img is None or img.ndim != 3 or img.shape[2] != 3:
            raise RobotError(self.url, "getimage", f"camera {camera!r}: not a PNG colour image")
        return img

    def status(self) -> dict[str, Any]:
        """Our fake server's `/status` (controller mode and target, request counters)."""
        payload = self._json("status")
        if not isinstance(payload, dict):
            raise RobotError(self.url, "status", "expected a JSON object")
        return payload

    def request_log(self, since: int = 0) -> list[dict[str, Any]]:
        """Our fake server's request log from entry `since` on: `{"i", "t", "route", "code", "body"}` each."""
        payload = self._json("request_log", {"since": int(since)})
        if not isinstance(payload, dict) or not isinstance(payload.get("entries"), list):
            raise RobotError(self.url, "request_log", "expected a JSON object with a list of entries")
        return payload["entries"]

    # ------------------------------------------------------------------ commands (never retried)
    def send_pose(self, pose7: Any) -> str:
        """Set the impedance controller's equilibrium pose [x, y, z, qx, qy, qz, qw] (base frame)."""
        try:
            arr = _finite_array(pose7, (7,), "pose")
        except ValueError as e:
            raise RobotError(self.url, "pose", f"refusing to send: {e}") from None
        return self._command("pose", {"arr": arr.tolist()})

    def open_gripper(self) -> str:
        return self._command("open_gripper")

    def close_gripper(self) -> str:
        return self._command("close_gripper")

    def move_gripper(self, pos: int) -> str:
        """Move to `pos` in 0..255 (0 open, 255 closed, as SERL's Robotiq convention)."""
        if isinstance(pos, bool) or not isinstance(pos, int | np.integer) or not 0 <= pos <= 255:
            raise RobotError(self.url, "move_gripper", f"refusing gripper_pos={pos!r}; allowed 0..255")
        return self._command("move_gripper", {"gripper_pos": int(pos)})

    def activate_gripper(self) -> str:
        return self._command("activate_gripper")

    def reset_gripper(self) -> str:
        return self._command("reset_gripper")

    def clear_error(self) -> str:
        return self._command("clearerr")

    def joint_reset(self) -> str:
        return self._command("jointreset", timeout=self.slow_timeout)

    def start_impedance(self) -> str:
        return self._command("startimp", timeout=self.slow_timeout)

    def stop_impedance(self) -> str:
        return self._command("stopimp", timeout=self.slow_timeout)

    def update_param(self, params: Mapping[str, float] | ctl.ImpedanceParams) -> str:
        """Set controller parameters (SERL names, or an ImpedanceParams converted to all of them)."""
        if not isinstance(params, Mapping):
            params = impedance_to_serl(params)
        try:
            check_serl_params(params)  # the server's validation
        except ValueError as e:
            raise RobotError(self.url, "update_param", f"refusing to send: {e}") from None
        return self._command("update_param", dict(params), timeout=max(self.timeout, 10.0))
