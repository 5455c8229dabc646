"""The fake robot's HTTP server against a `python -m symmgrid_mjx.fake_robot` process: state and kinematics,
motion, joint reset, gripper, SERL parameter names, the watchdog, the token, early rejects and a fuzz of
malformed requests (never a 5xx, never a traceback)."""

from __future__ import annotations

import http.client
import json
import random
import socket
import time

import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.client import FrankaClient, RobotError, impedance_from_serl, impedance_to_serl
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3

TOKEN = "test-token-123"  # conftest's server requires it


@pytest.fixture()
def client(server: FakeRobotProcess) -> FrankaClient:
    return FrankaClient(server.url, token=TOKEN, timeout=2.0)


def _raw(port: int, route: str, body: bytes = b"", token: str | None = TOKEN, method: str = "POST",
         headers: dict | None = None) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    h = {"Content-Type": "application/json"} | ({"X-Symmgrid-Token": token} if token else {})
    h |= headers or {}
    conn.request(method, "/" + route, body=body, headers=h)
    r = conn.getresponse()
    out = r.status, r.read()
    conn.close()
    return out


def _settle(client: FrankaClient, pose: np.ndarray, seconds: float) -> None:
    """Command `pose` at 10 Hz for `seconds` (keeps the watchdog fed)."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        client.send_pose(pose)
        time.sleep(0.1)


def test_getstate_shapes_and_kinematics(client: FrankaClient) -> None:
    s = client.get_state()
    shapes = {k: getattr(s, k).shape for k in ("pose", "vel", "force", "torque", "q", "dq", "jacobian")}
    assert shapes == {"pose": (7,), "vel": (6,), "force": (3,), "torque": (3,), "q": (7,), "dq": (7,),
                      "jacobian": (6, 7)}
    assert isinstance(s.gripper_pos, float) and 0.0 <= s.gripper_pos <= 1.0
    # pose is the TCP (xyzw), consistent with the analytic FK the controller uses; vel = J dq.
    p, r = fr3.tcp_fk(jnp.asarray(s.q, jnp.float32))
    np.testing.assert_allclose(s.pose[:3], np.asarray(p), atol=2e-4)
    jac = fr3.tcp_jacobian(jnp.asarray(s.q, jnp.float32))
    np.testing.assert_allclose(s.jacobian, np.asarray(jac), atol=1e-4)
    np.testing.assert_allclose(s.vel, s.jacobian @ s.dq, atol=1e-5)
    assert abs(np.linalg.norm(s.pose[3:]) - 1) < 1e-6
    assert np.linalg.norm(s.force) < 5.0  # free space, holding still: small external wrench
    np.testing.assert_allclose(client.get_pose(), s.pose, atol=1e-3)


def test_pose_moves_the_arm_and_jointreset_returns(client: FrankaClient) -> None:
    s0 = client.get_state()
    target = s0.pose.copy()
    target[0] += 0.01
    _settle(client, target, 1.5)
    s1 = client.get_state()
    assert np.linalg.norm(s1.pose[:3] - target[:3]) < 2e-3, (s1.pose, target)
    assert client.joint_reset().startswith("Reset")
    s2 = client.get_state()
    np.testing.assert_allclose(s2.pose[:3], s0.pose[:3], atol=2e-3)


def test_gripper_routes_move_the_fingers(client: FrankaClient) -> None:
    g0 = client.get_gripper()
    client.open_gripper()
    time.sleep(0.6)
    g_open = client.get_gripper()
    client.close_gripper()
    time.sleep(0.6)
    g_closed = client.get_gripper()
    client.move_gripper(191)  # back to the peg's grasp (opening 0.01 m per finger)
    time.sleep(0.6)
    assert g_open > 0.85 > g0 and g_closed < g0 < g_open
    assert abs(client.get_gripper() - g0) < 0.05
    with pytest.raises(RobotError, match="move_gripper.*0..255"):
        client.move_gripper(300)


def test_update_param_maps_serl_names(client: FrankaClient, server: FakeRobotProcess) -> None:
    client.update_param(ctl.PRECISION)
    params = client.status()["params"]
    assert params["translational_stiffness"] == 3000 and params["rotational_Ki"] == pytest.approx(0.1)
    client.update_param({"translational_clip_neg_y": 0.004})
    assert client.status()["params"]["translational_clip_neg_y"] == pytest.approx(0.004)
    client.update_param(ctl.COMPLIANCE)
    assert impedance_from_serl(impedance_to_serl(ctl.COMPLIANCE), ctl.ImpedanceParams()) == ctl.COMPLIANCE
    code, body = _raw(server.port, "update_param", b'{"translational_stiffness": -5}')
    assert code == 400 and b"out of range" in body
    with pytest.raises(RobotError, match="unknown parameter"):
        client.update_param({"warp_drive": 1.0})


def test_watchdog_holds_when_poses_stop(client: FrankaClient) -> None:
    client.clear_error()
    s0 = client.get_state()
    far = s0.pose.copy()
    far[1] += 0.05  # 5 cm: takes ~1 s under COMPLIANCE's 3 mm clip
    client.send_pose(far)
    time.sleep(1.2)
    st = client.status()["watchdog"]
    s1 = client.get_state()
    assert st["tripped"] and st["trips"] >= 1 and not st["armed"]
    assert s1.pose[1] - s0.pose[1] < 0.04  # stopped well short of the commanded target
    held = np.asarray(client.status()["target"])
    time.sleep(0.3)
    assert np.linalg.norm(client.get_state().pose[:3] - held[:3]) < 3e-3  # holding where it tripped
    client.joint_reset()


def test_token_is_required(server: FakeRobotProcess) -> None:
    with pytest.raises(RobotError, match=r"/getstate: HTTP 401"):
        FrankaClient(server.url, timeout=2.0).get_state()
    assert _raw(server.port, "getstate", token="wrong")[0] == 401


def _fuzz_cases(rng: random.Random, n: int) -> list[tuple[str, str, bytes, dict]]:
    routes = ["pose", "getstate", "move_gripper", "update_param", "getimage", "status", "debug_fault", "nope",
              "getstate/../../etc", "%00", "pose?x=1"]
    bodies = [b"{", b"[]", b"null", b'{"arr": "x"}', b'{"arr": [1, 2]}', b'{"arr": [NaN, 0, 0, 0, 0, 0, 1]}',
              b'{"arr": [1e999, 0, 0, 0, 0, 0, 1]}', b'{"arr": [0.5, 0, 0.3, 0, 0, 0, 0]}',
              b'{"arr": [9, 9, 9, 1, 0, 0, 0]}', b'{"arr": [true, 0, 0, 0, 0, 0, 1]}', b"\xff\xfe",
              b'{"gripper_pos": 999}', b'{"gripper_pos": "a"}', b'{"translational_stiffness": Infinity}',
              b'{"camera": 5}', b'{"camera": "nope"}', b'{"camera": "wrist_1", "width": 100000}',
              b'{"route": 1, "mode": "boom"}', b"[" * 5000 + b"]" * 5000, b'{"a": ' * 3000]
    cases = []
    for i in range(n):
        kind = i % 6
        route = rng.choice(routes)
        body = rng.choice(bodies)
        if kind == 0:
            cases.append(("POST", route, body, {}))
        elif kind == 1:
            cases.append((rng.choice(["GET", "PUT", "DELETE", "FOO", "PATCH"]), route, body, {}))
        elif kind == 2:
            bad_len = rng.choice(["-1", "abc", "99999999", "1e3"])
            cases.append(("POST", route, body, {"Content-Length": bad_len}))
        elif kind == 3:
            cases.append(("POST", route, body, {"X-Symmgrid-Token": rng.choice(["", "bad", TOKEN[:-1]])}))
        elif kind == 4:
            cases.append(("RAW", "", bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 200))), {}))
        else:
            arr = [rng.uniform(-5, 5) for _ in range(7)]
            cases.append(("POST", "pose", json.dumps({"arr": arr}).encode(), {}))
    return cases


def _send_fuzz(port: int, method: str, route: str, body: bytes, headers: dict) -> int | None:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        if method == "RAW":
            s.sendall(body + b"\r\n\r\n")
        else:
            h = {"X-Symmgrid-Token": TOKEN, "Content-Length": str(len(body))} | headers
            head = f"{method} /{route} HTTP/1.1\r\nHost: x\r\n"
            head += "".join(f"{k}: {v}\r\n" for k, v in h.items())
            s.sendall(head.encode() + b"\r\n" + body)
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    if not data.startswith(b"HTTP/"):
        return None  # e.g. an HTTP/0.9-style line answered without a status line, or a closed socket
    line = data.split(b"\r\n", 1)[0].decode("latin-1")
    assert b"Traceback" not in data
    return int(line.split()[1])


def test_early_reject_with_unread_body_is_still_answered(server: FakeRobotProcess) -> None:
    # 405/401/413 are decided before the body is read; closing on unread input would send an RST.
    big = b'{"a": ' * 10000
    cases = [("GET", "getimage", big, {}), ("POST", "pose", big, {"X-Symmgrid-Token": "bad"}),
             ("POST", "pose", big * 2, {})]
    codes = [_send_fuzz(server.port, *c) for c in cases for _ in range(20)]
    assert codes == [405] * 20 + [401] * 20 + [413] * 20


def test_fuzz_malformed_requests_never_5xx(client: FrankaClient, server: FakeRobotProcess) -> None:
    cases = _fuzz_cases(random.Random(0), 600)
    t0 = time.monotonic()
    codes = [_send_fuzz(server.port, *c) for c in cases]
    assert time.monotonic() - t0 < 60
    got = [c for c in codes if c is not None]
    assert len(got) >= 500
    assert all(c < 500 for c in got), sorted(set(got))
    assert sum(400 <= c < 500 for c in got) >= 450  # mostly refused; a few random poses are valid
    assert server.alive()
    assert client.get_state().pose.shape == (7,)  # still serving
    assert "500" not in client.status()["status_codes"]
    client.joint_reset()
