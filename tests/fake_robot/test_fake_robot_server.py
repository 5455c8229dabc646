"""The fake robot's HTTP server against a `python -m symmgrid_mjx.fake_robot` process: state and kinematics,
SERL's quaternion convention, motion, joint reset, gripper (a held tool stops the fingers; SERL's clip and
gripper routes), SERL parameter names and ranges, the target held when poses stop, the token, the request
log, early rejects and a fuzz of malformed or overflowing requests (never a 5xx, never a traceback)."""

from __future__ import annotations

import http.client
import json
import random
import socket
import time

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.client import FrankaClient, RobotError
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3
from symmgrid_mjx.robot.update_param import impedance_from_serl, impedance_to_serl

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
    """Command `pose` at 10 Hz for `seconds`."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        client.send_pose(pose)
        time.sleep(0.1)


def test_getstate_shapes_and_kinematics(client: FrankaClient) -> None:
    s = client.get_state()
    shapes = {k: getattr(s, k).shape for k in ("pose", "vel", "force", "torque", "q", "dq", "jacobian")}
    assert shapes == {"pose": (7,), "vel": (6,), "force": (3,), "torque": (3,), "q": (7,), "dq": (7,),
                      "jacobian": (6, 7)}
    assert isinstance(s.gripper_pos, float) and 0.0 <= s.gripper_pos <= 2 * fr3.FINGER_MAX  # metres
    # pose is the TCP (xyzw), consistent with the analytic FK the controller uses; vel = J dq.
    p, r = fr3.tcp_fk(jnp.asarray(s.q, jnp.float32))
    np.testing.assert_allclose(s.pose[:3], np.asarray(p), atol=2e-4)
    jac = fr3.tcp_jacobian(jnp.asarray(s.q, jnp.float32))
    np.testing.assert_allclose(s.jacobian, np.asarray(jac), atol=1e-4)
    np.testing.assert_allclose(s.vel, s.jacobian @ s.dq, atol=1e-5)
    assert abs(np.linalg.norm(s.pose[3:]) - 1) < 1e-6
    assert np.linalg.norm(s.force) < 5.0  # free space, holding still: small external wrench
    np.testing.assert_allclose(client.get_pose(), s.pose, atol=1e-3)


def test_quaternion_is_reported_as_serl_server_does(client: FrankaClient) -> None:
    """franka_server.py reports `R.from_matrix(O_T_EE[:3, :3]).as_quat()`: SciPy's sign (the largest
    component positive), not w >= 0; with the tool down (rx near pi) x > 0 on every reading."""
    s0 = client.get_state()
    quats = []
    for rz in (-0.5, -0.2, 0.0, 0.3, 0.5):  # about the reset pose, across the peg's rz range
        e = Rotation.from_quat(s0.pose[3:]).as_euler("xyz")
        e[2] += rz
        target = np.concatenate([s0.pose[:3], Rotation.from_euler("xyz", e).as_quat()])
        _settle(client, target, 0.6)
        quats.append(client.get_state().pose[3:])
    for q in quats:
        np.testing.assert_allclose(q, Rotation.from_matrix(Rotation.from_quat(q).as_matrix()).as_quat(), atol=1e-6)
        assert q[0] > 0.8  # tool down: x is the largest component
    assert min(float(np.dot(a, b)) for a, b in zip(quats, quats[1:], strict=False)) > 0.9  # no sign flips
    client.joint_reset()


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


def test_gripper_routes_move_the_fingers(client: FrankaClient, server: FakeRobotProcess) -> None:
    g0 = client.get_gripper()  # closed on the held peg
    client.open_gripper()
    time.sleep(0.6)
    g_open = client.get_gripper()
    client.close_gripper()
    time.sleep(0.6)
    g_closed = client.get_gripper()
    # The Franka hand's finger-position sum in metres (franka_gripper_server.py).
    assert g0 == pytest.approx(0.02, abs=1e-4) and g_open > 0.075
    assert abs(g_closed - g0) < 1e-3  # the fingers stop on the peg, as the simulation holds it
    # SERL clips move_gripper to 0..255 (franka_server.py) instead of refusing; for the Franka hand
    # width = pos / 2550 m (franka_gripper_server.py `move`): 0 closed, 255 open (0.1 m, capped at 0.08).
    assert _raw(server.port, "move_gripper", b'{"gripper_pos": 300.7}') == (200, b"Moved Gripper\n")
    time.sleep(0.6)
    assert client.get_gripper() > 0.075  # 255: open
    assert _raw(server.port, "move_gripper", b'{"gripper_pos": 102}')[0] == 200
    time.sleep(0.6)
    assert client.get_gripper() == pytest.approx(0.04, abs=1e-3)  # 102 / 2550 = 0.04 m
    assert _raw(server.port, "move_gripper", b'{"gripper_pos": -40}')[0] == 200
    time.sleep(0.6)
    assert abs(client.get_gripper() - g0) < 1e-3  # 0: closed, stopped by the peg
    st = client.status()
    assert st["finger_target"] == pytest.approx(st["finger_min"])
    for body in (b'{"gripper_pos": ' + b"9" * 400 + b"}", b'{"gripper_pos": 1e999}', b'{"gripper_pos": "x"}',
                 b"{}"):
        code, text = _raw(server.port, "move_gripper", body)
        assert code == 400 and text.count(b"\n") == 1 and b"gripper_pos" in text and b"0..255" in text, text
    with pytest.raises(RobotError, match="move_gripper.*0..255"):
        client.move_gripper(300)  # the client refuses before sending
    assert client.activate_gripper() == "Activated" and client.reset_gripper() == "Reset"  # SERL's routes
    assert abs(client.get_gripper() - g0) < 1e-3  # the Franka hand's server does nothing on these


def test_update_param_maps_serl_names(server: FakeRobotProcess) -> None:
    # Each new parameter set compiles the fake robot's controller before it answers: seconds alone, over the
    # client's 10 s floor on a loaded 2-core machine (CI), so this client waits longer.
    client = FrankaClient(server.url, token=TOKEN, timeout=60.0)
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
    # The real controller's ranges (serl_franka_controllers cfg/compliance_param.cfg): over the top refused,
    # the top accepted (in one update: each new parameter set compiles the controller).
    tops = {"nullspace_stiffness": 100, "translational_stiffness": 6000, "rotational_stiffness": 300,
            "translational_damping": 400, "rotational_damping": 30, "translational_clip_x": 0.1,
            "rotational_Ki": 100, "joint1_nullspace_stiffness": 100}
    for name, top in tops.items():
        code, body = _raw(server.port, "update_param", json.dumps({name: top * 1.01 + 0.001}).encode())
        assert code == 400 and body.count(b"\n") == 1 and name.encode() in body and b"allowed: 0.." in body, body
    assert _raw(server.port, "update_param", b'{"nullspace_stiffness": 1e5}')[0] == 400
    client.stop_impedance()  # the tops together are not a set to run the arm with
    client.update_param(tops)
    assert {k: client.status()["params"][k] for k in tops} == tops
    client.update_param(ctl.COMPLIANCE)
    client.start_impedance()
    for raw in (b"9" * 400, b"-" + b"9" * 400, b"1e999"):
        code, body = _raw(server.port, "update_param", b'{"rotational_damping": ' + raw + b"}")
        assert code == 400 and b"rotational_damping" in body and b"not a finite number" in body, body
    # Values persist through /jointreset, as on SERL's stack (the ROS parameter server keeps them).
    client.update_param({"nullspace_stiffness": 5.0})
    client.joint_reset()
    assert client.status()["params"]["nullspace_stiffness"] == 5.0
    client.update_param(ctl.COMPLIANCE)


def test_target_is_held_when_poses_stop(client: FrankaClient) -> None:
    """SERL's controller keeps the last equilibrium pose however long the client pauses (no watchdog)."""
    s0 = client.get_state()
    far = s0.pose.copy()
    far[1] += 0.05  # 5 cm: takes ~1 s under COMPLIANCE's 3 mm clip
    client.send_pose(far)
    time.sleep(2.5)  # a pause, as SERL's 0.6 s gripper and 0.5 s reset waits, only longer
    st = client.status()
    assert "watchdog" not in st and st["last_pose_age_s"] > 2.0
    np.testing.assert_allclose(st["target"][:3], far[:3], atol=1e-6)  # never replaced
    assert np.linalg.norm(client.get_state().pose[:3] - far[:3]) < 3e-3  # got there
    client.joint_reset()


def test_request_log_records_every_request(client: FrankaClient, server: FakeRobotProcess) -> None:
    start = client.request_log()[-1]["i"] + 1
    s = client.get_state()
    client.clear_error()
    client.send_pose(s.pose)
    _raw(server.port, "pose", b'{"arr": [1]}')
    log = client.request_log(since=start)
    assert [(e["route"], e["code"]) for e in log] == [("getstate", 200), ("clearerr", 200), ("pose", 200),
                                                       ("pose", 400)]
    assert log[2]["body"]["arr"] == pytest.approx(s.pose.tolist()) and log[0]["body"] is None
    assert [e["i"] for e in log] == list(range(start, start + 4)) and log[0]["t"] <= log[3]["t"]
    code, text = _raw(server.port, "request_log", b'{"since": -1}')
    assert code == 400 and b"since" in text


def test_overflowing_numbers_are_refused_in_one_line(server: FakeRobotProcess) -> None:
    """10**400 parses as a Python int and overflows a float: a 4xx naming the field, never a 500."""
    huge = "9" * 400
    cases = [("pose", f'{{"arr": [0.5, 0, 0.3, 1, 0, 0, {huge}]}}', b"arr[6]"),
             ("pose", f'{{"arr": [-{huge}, 0, 0.3, 1, 0, 0, 0]}}', b"arr[0]"),
             ("pose", '{"arr": [0.5, 0, 1e999, 1, 0, 0, 0]}', b"arr[2]"),
             ("move_gripper", f'{{"gripper_pos": {huge}}}', b"gripper_pos"),
             ("move_gripper", f'{{"gripper_pos": -{huge}.5}}', b"gripper_pos"),
             ("update_param", f'{{"translational_stiffness": {huge}}}', b"translational_stiffness"),
             ("update_param", '{"rotational_clip_x": -1e999}', b"rotational_clip_x"),
             ("debug_fault", f'{{"route": "pose", "mode": "delay", "seconds": {huge}}}', b"seconds"),
             ("getimage", f'{{"camera": "wrist_1", "width": {huge}}}', b"width"),
             ("request_log", f'{{"since": -{huge}}}', b"since")]
    for route, body, name in cases:
        code, text = _raw(server.port, route, body.encode())
        assert 400 <= code < 500 and text.count(b"\n") == 1 and name in text and len(text) < 600, (route, text)
        assert b"allowed" in text, text


def test_token_is_required(server: FakeRobotProcess) -> None:
    with pytest.raises(RobotError, match=r"/getstate: HTTP 401"):
        FrankaClient(server.url, timeout=2.0).get_state()
    assert _raw(server.port, "getstate", token="wrong")[0] == 401


def _fuzz_cases(rng: random.Random, n: int) -> list[tuple[str, str, bytes, dict]]:
    routes = ["pose", "getstate", "move_gripper", "update_param", "getimage", "status", "debug_fault", "nope",
              "getstate/../../etc", "%00", "pose?x=1", "request_log", "activate_gripper"]
    huge = b"9" * 400  # 10**400: an OverflowError once converted to a float
    bodies = [b"{", b"[]", b"null", b'{"arr": "x"}', b'{"arr": [1, 2]}', b'{"arr": [NaN, 0, 0, 0, 0, 0, 1]}',
              b'{"arr": [0.5, 0, 0.3, ' + huge + b', 0, 0, 1]}', b'{"arr": [-' + huge + b', 0, 0.3, 1, 0, 0, 0]}',
              b'{"gripper_pos": ' + huge + b"}", b'{"translational_stiffness": ' + huge + b"}",
              b'{"nullspace_stiffness": 1e308, "rotational_clip_x": -' + huge + b"}",
              b'{"arr": [0.5, 0, 0.3, 1e308, 1e308, 0, 0]}', b'{"since": ' + huge + b"}",
              b'{"camera": "wrist_1", "width": ' + huge + b"}", b'{"route": "pose", "mode": "delay", "seconds": '
              + huge + b"}",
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
