"""FrankaClient: URL checks, SERL parameter names, an unreachable server, and against a fake-robot process
the timeouts, retries (reads only, never commands) and the rejection of malformed or non-finite answers."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hw_testutil import TOKEN, free_port, start_server

from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.client import URL_FORM, FrankaClient, RobotError, parse_robot_url
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot.update_param import (
    SERL_PARAM_RANGES,
    check_serl_params,
    impedance_from_serl,
    impedance_to_serl,
    serl_param_names,
)


@pytest.fixture(scope="module")
def server():
    srv = start_server("--debug", env={"SYMMGRID_ROBOT_TOKEN": TOKEN})  # the token from the environment
    yield srv
    code = srv.stop()
    assert "Traceback" not in srv.stderr_text()
    assert code == 0, srv.stderr_text()[-500:]


@pytest.fixture()
def client(server: FakeRobotProcess) -> FrankaClient:
    return FrankaClient(server.url, token=TOKEN, timeout=2.0)


@pytest.mark.parametrize(("url", "want"), [
    ("http://127.0.0.1:5000/", ("http", "127.0.0.1", 5000, "/")),
    ("http://robot.local", ("http", "robot.local", 80, "/")),
    ("https://10.0.0.2:8443/franka", ("https", "10.0.0.2", 8443, "/franka/")),
])
def test_robot_url_accepted(url: str, want: tuple) -> None:
    assert parse_robot_url(url) == want
    c = FrankaClient(url)
    assert (c.scheme, c.host, c.port, c.prefix) == want and c.url.endswith("/")


@pytest.mark.parametrize(("url", "why"), [
    ("ftp://x", "scheme 'ftp'"), ("127.0.0.1:5000", "scheme"), ("http://:5000/", "no host"),
    ("http://127.0.0.1:99999/", "port '99999'"), ("http://127.0.0.1:0/", "port '0'"),
    ("http://127.0.0.1:abc/", "port 'abc'"), ("http://127.0.0.1:5000/?x=1", "query"),
    ("http://127.0.0.1 :5000/", "spaces"), ("", "empty"),
])
def test_robot_url_refused_in_one_line(url: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        parse_robot_url(url)
    with pytest.raises(ValueError) as e:
        FrankaClient(url)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"robot URL {url!r} is invalid (") and msg.endswith(URL_FORM)


def test_serl_parameter_names_round_trip_and_refusals() -> None:
    for p in (ctl.COMPLIANCE, ctl.PRECISION, ctl.ImpedanceParams()):
        body = impedance_to_serl(p)
        assert set(body) == set(serl_param_names())
        assert impedance_from_serl(body, ctl.ImpedanceParams()) == p
    part = impedance_from_serl({"translational_clip_neg_y": 0.004, "rotational_ki": 0.2}, ctl.COMPLIANCE)
    assert part.translational_clip_neg[1] == 0.004 and part.rotational_ki == 0.2
    assert part.translational_clip_neg[0] == ctl.COMPLIANCE.translational_clip_neg[0]
    for bad, why in (({"warp_drive": 1.0}, "unknown parameter"), ({"translational_stiffness": -5}, "out of range"),
                     ({"rotational_damping": float("nan")}, "finite"), ({"nullspace_stiffness": True}, "finite"),
                     ({"nullspace_stiffness": 10**400}, r"=<integer of ~401 digits> is not a finite number"),
                     ({"nullspace_stiffness": 1e5}, r"=100000 out of range; allowed: 0\.\.100 "),
                     ({"translational_stiffness": 6000.5}, r"allowed: 0\.\.6000"),
                     ({"rotational_clip_neg_z": 0.2}, r"allowed: 0\.\.0\.1 ")):
        with pytest.raises(ValueError, match=why):
            check_serl_params(bad)
    # serl_franka_controllers cfg/compliance_param.cfg: every name has its range, the defaults inside.
    assert set(SERL_PARAM_RANGES) == set(serl_param_names())
    check_serl_params(impedance_to_serl(ctl.ImpedanceParams()) | {"translational_stiffness": 6000,
                                                                   "rotational_Ki": 100})
    c = FrankaClient(f"http://127.0.0.1:{free_port()}/")
    with pytest.raises(RobotError, match="update_param: refusing to send: unknown parameter"):
        c.update_param({"warp_drive": 1.0})
    assert c.requests_sent == 0  # refused before anything was sent


def test_server_not_running_is_a_clear_error() -> None:
    url = f"http://127.0.0.1:{free_port()}/"
    c = FrankaClient(url, timeout=0.5, retries=2, backoff=0.01)
    with pytest.raises(RobotError) as e:
        c.get_state()
    msg = str(e.value)
    assert "/getstate" in msg and "connection refused" in msg and "3 attempts" in msg and "\n" not in msg
    with pytest.raises(RobotError, match="/pose: connection refused"):  # a command is tried once
        c.send_pose([0.5, 0, 0.3, 1, 0, 0, 0])
    assert c.requests_sent == 4


def test_token_from_the_environment_is_required(server: FakeRobotProcess) -> None:
    with pytest.raises(RobotError, match=r"/getstate: HTTP 401: missing or wrong X-Symmgrid-Token"):
        FrankaClient(server.url, timeout=2.0).get_state()
    assert FrankaClient(server.url, token=TOKEN, timeout=2.0).get_state().pose.shape == (7,)


def test_slow_response_times_out_and_pose_is_never_retried(client: FrankaClient, server: FakeRobotProcess) -> None:
    fast = FrankaClient(server.url, token=TOKEN, timeout=0.3, retries=1, backoff=0.01)
    client.request("debug_fault", {"route": "getstate", "mode": "delay", "seconds": 1.0, "count": 2})
    t0 = time.monotonic()
    with pytest.raises(RobotError, match=r"/getstate: timed out after 0.3 s \(after 2 attempts\)"):
        fast.get_state()
    assert time.monotonic() - t0 < 1.5
    before = client.status()["requests"].get("pose", 0)
    client.request("debug_fault", {"route": "pose", "mode": "delay", "seconds": 1.0, "count": 1})
    with pytest.raises(RobotError, match=r"/pose: timed out"):
        fast.send_pose(client.get_state().pose)
    time.sleep(1.1)
    assert client.status()["requests"]["pose"] == before + 1  # sent exactly once


def test_malformed_json_and_nan_state_are_rejected(client: FrankaClient) -> None:
    client.request("debug_fault", {"route": "getstate", "mode": "malformed", "count": 1})
    with pytest.raises(RobotError, match="/getstate: malformed JSON"):
        client.get_state()
    client.request("debug_fault", {"route": "getstate", "mode": "nan", "count": 1})
    with pytest.raises(RobotError, match="/getstate: invalid state: force has non-finite values"):
        client.get_state()
    assert np.all(np.isfinite(client.get_state().force))  # faults consumed; normal service again
    with pytest.raises(RobotError, match="/pose: refusing to send: pose has non-finite"):
        client.send_pose([0.5, np.nan, 0.3, 1, 0, 0, 0])
    with pytest.raises(RobotError, match="/pose: refusing to send: pose has shape"):
        client.send_pose([0.5, 0.3, 1, 0, 0, 0])
