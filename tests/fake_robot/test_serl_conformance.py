"""Conformance with SERL's own client: the requests SERL's `FrankaEnv` makes for peg insertion during `reset()`
and 10 `step()`s, replayed against a fake-robot process (routes, payloads, order, answers), and our
`RealFrankaEnv`'s reset and steps checked on the fake server's request log against the same sequence.

The replay is our transcription of rail-berkeley/serl cd5f7e7, serl_robot_infra/franka_env/:
envs/franka_env.py (`FrankaEnv.reset`, `go_to_rest`, `interpolate_move`, `step`, `clip_safety_box`,
`_send_pos_command`, `_send_gripper_command`, `_update_currpos`), envs/peg_env/franka_peg_insert.py
(`go_to_rest`), envs/peg_env/config.py (the values), envs/wrappers.py (`GripperCloseEnv`: the 7th action
is 0) and utils/rotations.py (`euler_2_quat`). Camera reads are local to SERL's env (no requests), and
RelativeFrame only changes the action values, so actions here are given in the base frame.
"""

from __future__ import annotations

import http.client
import json
import os
import re
import time
import urllib.parse
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from serl_testutil import euler_2_quat

from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.client import FrankaClient
from symmgrid_mjx.hardware.real_env import RealFrankaEnv

HEADLESS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "JAX_PLATFORMS": "cpu", "SYMMGRID_ROBOT_TOKEN": "",
            "JAX_COMPILATION_CACHE_DIR": os.environ.get("SYMMGRID_TEST_JAX_CACHE", "")}  # tests/conftest.py's

# envs/peg_env/config.py (PegEnvConfig)
TARGET_POSE = np.array([0.5906439143742067, 0.07771711953459341, 0.0937835826958042, 3.1099675, 0.0146619,
                        -0.0078615])
RESET_POSE = TARGET_POSE + np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
ACTION_SCALE = np.array([0.02, 0.1, 1])
RANDOM_XY_RANGE, RANDOM_RZ_RANGE = 0.05, np.pi / 6
ABS_POSE_LIMIT_LOW = TARGET_POSE - np.array([RANDOM_XY_RANGE, RANDOM_XY_RANGE, 0.0, 0.01, 0.01, RANDOM_RZ_RANGE])
ABS_POSE_LIMIT_HIGH = TARGET_POSE + np.array([RANDOM_XY_RANGE, RANDOM_XY_RANGE, 0.1, 0.01, 0.01, RANDOM_RZ_RANGE])
_CLIPS = ("x", "y", "z", "neg_x", "neg_y", "neg_z")
COMPLIANCE_PARAM = {
    "translational_stiffness": 2000, "translational_damping": 89, "rotational_stiffness": 150,
    "rotational_damping": 7, "translational_Ki": 0, "rotational_Ki": 0,
    **{f"translational_clip_{a}": 0.003 if a[-1] in "xy" else 0.01 for a in _CLIPS},
    **{f"rotational_clip_{a}": 0.02 for a in _CLIPS},
}
PRECISION_PARAM = {
    "translational_stiffness": 3000, "translational_damping": 89, "rotational_stiffness": 300,
    "rotational_damping": 9, "translational_Ki": 0.1, "rotational_Ki": 0.1,
    **{f"translational_clip_{a}": 0.01 for a in _CLIPS}, **{f"rotational_clip_{a}": 0.05 for a in _CLIPS},
}
HZ = 10
# franka_server.py: the text each command route answers.
SERL_TEXT = {"update_param": "Updated compliance parameters", "close_gripper": "Closed", "open_gripper": "Opened",
             "clearerr": "Clear", "pose": "Moved", "jointreset": "Reset Joint"}
STATE_SHAPES = {"pose": (7,), "vel": (6,), "force": (3,), "torque": (3,), "q": (7,), "dq": (7,),
                "jacobian": (6, 7)}
# The commands of SERL's first peg reset, reads left out and each run of (/clearerr, /pose) pairs as "move":
# COMPLIANCE, close on the peg, hold + lift 0.1 m, PRECISION, the 15-point move, COMPLIANCE, clearerr.
SERL_RESET_COMMANDS = ["update_param:compliance", "close_gripper", "move", "update_param:precision", "move",
                       "update_param:compliance", "clearerr"]
READS = {"getstate", "getimage", "status", "request_log", "get_gripper", "getpos"}


class SerlPegEnv:
    """The requests of SERL's FrankaPegInsert (under GripperCloseEnv), made as `requests.post` makes them
    (`json=` gives a JSON body, none gives an empty one). Each answer is kept in `calls`."""

    def __init__(self, url: str, rng: np.random.Generator) -> None:
        parts = urllib.parse.urlsplit(url)
        self.host, self.port = parts.hostname, parts.port
        self.rng = rng
        self.resetpos = np.concatenate([RESET_POSE[:3], euler_2_quat(RESET_POSE[3:])])
        self.currpos = self.resetpos.copy()
        self.gripper_binary_state = 0
        self.cycle_count, self.joint_reset_cycle = 0, 200
        self.calls: list[dict[str, Any]] = []
        self.readings: list[dict[str, Any]] = []
        self.waypoints: list[np.ndarray] = []

    def post(self, route: str, payload: dict | None = None) -> dict[str, Any]:
        body = b"" if payload is None else json.dumps(payload, allow_nan=False).encode()
        headers = {"Content-Length": str(len(body))} | ({"Content-Type": "application/json"} if payload else {})
        conn = http.client.HTTPConnection(self.host, self.port, timeout=15)
        try:
            conn.request("POST", "/" + route, body=body, headers=headers)
            r = conn.getresponse()
            call = {"route": route, "payload": payload, "status": r.status,
                    "ctype": r.getheader("Content-Type", ""), "data": r.read()}
        finally:
            conn.close()
        self.calls.append(call)
        return call

    # franka_env.py
    def _recover(self) -> None:
        self.post("clearerr")

    def _send_pos_command(self, pos: np.ndarray) -> None:
        self._recover()
        arr = np.array(pos).astype(np.float32)
        self.post("pose", {"arr": arr.tolist()})

    def _send_gripper_command(self, pos: float) -> bool:
        if pos <= -0.5 and self.gripper_binary_state == 0:
            self.post("close_gripper")
            time.sleep(0.6)
            self.gripper_binary_state = 1
            return True
        if pos >= 0.5 and self.gripper_binary_state == 1:
            self.post("open_gripper")
            time.sleep(0.6)
            self.gripper_binary_state = 0
            return True
        return False

    def _update_currpos(self) -> None:
        call = self.post("getstate")
        ps = json.loads(call["data"])
        self.readings.append(ps)
        self.currpos[:] = np.array(ps["pose"])
        np.reshape(np.array(ps["jacobian"]), (6, 7))  # as SERL reads it

    def interpolate_move(self, goal: np.ndarray, timeout: float) -> None:
        steps = int(timeout * HZ)
        self._update_currpos()
        path = np.linspace(self.currpos, goal, steps)
        for p in path:
            self.waypoints.append(p.copy())
            self._send_pos_command(p)
            time.sleep(1 / HZ)
        self._update_currpos()

    def clip_safety_box(self, pose: np.ndarray) -> np.ndarray:
        pose[:3] = np.clip(pose[:3], ABS_POSE_LIMIT_LOW[:3], ABS_POSE_LIMIT_HIGH[:3])
        euler = Rotation.from_quat(pose[3:]).as_euler("xyz")
        sign = np.sign(euler[0])
        euler[0] = sign * np.clip(np.abs(euler[0]), ABS_POSE_LIMIT_LOW[3], ABS_POSE_LIMIT_HIGH[3])
        euler[1:] = np.clip(euler[1:], ABS_POSE_LIMIT_LOW[4:], ABS_POSE_LIMIT_HIGH[4:])
        pose[3:] = Rotation.from_euler("xyz", euler).as_quat()
        return pose

    def base_go_to_rest(self, joint_reset: bool) -> None:
        self.post("update_param", PRECISION_PARAM)
        time.sleep(0.5)
        if joint_reset:
            self.post("jointreset")
            time.sleep(0.5)
        reset_pose = self.resetpos.copy()  # RANDOM_RESET = True
        reset_pose[:2] += self.rng.uniform(-RANDOM_XY_RANGE, RANDOM_XY_RANGE, (2,))
        euler_random = TARGET_POSE[3:].copy()
        euler_random[-1] += self.rng.uniform(-RANDOM_RZ_RANGE, RANDOM_RZ_RANGE)
        reset_pose[3:] = euler_2_quat(euler_random)
        self.reset_goal = reset_pose.copy()
        self.interpolate_move(reset_pose, timeout=1.5)
        self.post("update_param", COMPLIANCE_PARAM)

    # franka_peg_insert.py
    def go_to_rest(self, joint_reset: bool = False) -> None:
        self._send_gripper_command(-1)
        self._update_currpos()
        self._send_pos_command(self.currpos)
        time.sleep(0.5)
        self._update_currpos()
        reset_pose = self.currpos.copy()
        reset_pose[2] += 0.10
        self.interpolate_move(reset_pose, timeout=1)
        self.base_go_to_rest(joint_reset)

    def reset(self) -> None:
        self.post("update_param", COMPLIANCE_PARAM)
        self.cycle_count += 1
        joint_reset = self.cycle_count % self.joint_reset_cycle == 0
        self.go_to_rest(joint_reset=joint_reset)
        self._recover()
        self._update_currpos()

    def step(self, action: np.ndarray) -> None:
        start_time = time.time()
        action = np.clip(action, -1.0, 1.0)
        nextpos = self.currpos.copy()
        nextpos[:3] = nextpos[:3] + action[:3] * ACTION_SCALE[0]
        nextpos[3:] = (Rotation.from_euler("xyz", action[3:6] * ACTION_SCALE[1])
                       * Rotation.from_quat(self.currpos[3:])).as_quat()
        self._send_gripper_command(action[6] * ACTION_SCALE[2])
        self._send_pos_command(self.clip_safety_box(nextpos))
        time.sleep(max(0, (1.0 / HZ) - (time.time() - start_time)))
        self._update_currpos()


def _param_kind(body: Any) -> str:
    """"compliance" / "precision" if `body` holds SERL's peg COMPLIANCE_PARAM / PRECISION_PARAM values."""
    for name, ref in (("compliance", COMPLIANCE_PARAM), ("precision", PRECISION_PARAM)):
        if isinstance(body, dict) and all(body.get(k) == pytest.approx(v) for k, v in ref.items()):
            return name
    return "other"


def _commands(entries: list[dict[str, Any]]) -> list[str]:
    """Command routes in order, reads left out, runs of (/clearerr, /pose) as "move"."""
    toks = []
    for e in entries:
        if e["route"] in READS:
            continue
        toks.append(f"update_param:{_param_kind(e['body'])}" if e["route"] == "update_param" else e["route"])
    text = re.sub(r"(clearerr pose ?)+", "move ", " ".join(toks) + " ")
    return text.split()


@pytest.fixture(scope="module")
def server():
    """No token: SERL's env sends none."""
    srv = FakeRobotProcess(env=HEADLESS)
    yield srv
    code = srv.stop()
    assert "Traceback" not in srv.stderr_text()
    assert code == 0, srv.stderr_text()[-500:]


def test_serl_frankaenv_reset_and_10_steps_are_served(server: FakeRobotProcess) -> None:
    client = FrankaClient(server.url, timeout=5.0)
    g0 = client.get_gripper()  # the fingers on the held peg
    # Where a previous episode may leave the arm: SERL's box keeps rx's sign, so rx = -3.11 (past pi) is
    # inside it. SciPy's sign there is x > 0, w < 0; a w >= 0 reading (x < 0) would put the reset's linear
    # interpolation towards euler_2_quat's x > 0 goal through near-zero quaternions (refused with 422).
    euler = TARGET_POSE[3:] * [-1, 1, 1]
    past_pi = np.concatenate([RESET_POSE[:3], Rotation.from_euler("xyz", euler).as_quat()])
    for _ in range(15):
        client.send_pose(past_pi)
        time.sleep(0.1)
    assert client.get_state().pose[6] < 0  # w < 0, as SERL's server reports it
    start = client.request_log()[-1]["i"] + 1
    env = SerlPegEnv(server.url, np.random.default_rng(0))
    env.reset()
    n_reset, n_reset_readings = len(env.calls), len(env.readings)
    actions = np.random.default_rng(1).uniform(-1, 1, (10, 7))
    actions[:, 6] = 0.0  # GripperCloseEnv
    for a in actions:
        env.step(a)

    # Every request accepted (none of the reset's interpolated poses refused), SERL's answers.
    assert [(c["route"], c["status"]) for c in env.calls if c["status"] != 200] == []
    for c in env.calls:
        if c["route"] in SERL_TEXT:
            assert c["data"].decode().strip() == SERL_TEXT[c["route"]], c
    for ps in env.readings:
        assert set(ps) == {*STATE_SHAPES, "gripper_pos"}
        for k, shape in STATE_SHAPES.items():
            arr = np.asarray(ps[k], np.float64)
            assert arr.shape == shape and np.all(np.isfinite(arr)), k
        assert isinstance(ps["gripper_pos"], float)
    # The route sequence, as SERL's source makes it (first reset: the gripper closes; no joint reset).
    routes = [c["route"] for c in env.calls]
    lift = ["getstate"] + ["clearerr", "pose"] * 10 + ["getstate"]
    move = ["getstate"] + ["clearerr", "pose"] * 15 + ["getstate"]
    assert routes[:n_reset] == (["update_param", "close_gripper", "getstate", "clearerr", "pose", "getstate", *lift,
                                 "update_param", *move, "update_param", "clearerr", "getstate"])
    assert routes[n_reset:] == ["clearerr", "pose", "getstate"] * 10
    log = client.request_log(since=start)
    assert _commands(log[:n_reset]) == SERL_RESET_COMMANDS
    # The fake server saw exactly these requests, in order, with these bodies.
    assert [(e["route"], e["code"]) for e in log] == [(r, 200) for r in routes]
    for e, c in zip(log, env.calls, strict=True):
        assert e["body"] == c["payload"]

    # Quaternions as SERL's server reports them, so the linear interpolation stays near unit length.
    quats = np.array([ps["pose"][3:] for ps in env.readings])
    for q in quats:
        np.testing.assert_allclose(q, Rotation.from_matrix(Rotation.from_quat(q).as_matrix()).as_quat(), atol=1e-6)
    assert np.min(np.sum(quats[1:] * quats[:-1], axis=1)) > 0.9  # no sign flips between readings
    assert min(np.linalg.norm(w[3:]) for w in env.waypoints) > 0.95
    # The reset got there, and the gripper still holds the peg as the simulation does.
    reset_reading = np.array(env.readings[n_reset_readings - 1]["pose"])
    assert np.linalg.norm(reset_reading[:3] - env.reset_goal[:3]) < 0.02
    assert abs(env.readings[-1]["gripper_pos"] - g0) < 1e-3
    assert all(int(k) < 500 for k in client.status()["status_codes"])


def test_real_env_reset_and_steps_follow_serl_sequence(server: FakeRobotProcess) -> None:
    """Our reset makes SERL's requests in SERL's order with SERL's bodies and waits: the routes of the SERL
    replay above (then the cameras, served by the fake robot), COMPLIANCE / PRECISION as config.py has them,
    the 10-pose lift and the 15-pose move linear in all 7 values, the goal's quaternion `euler_2_quat`'s.
    Its steps are SERL's: /clearerr, /pose, /getstate (then the cameras)."""
    client = FrankaClient(server.url, timeout=5.0)
    client.open_gripper()  # a previous client's gripper state, which the reset must not keep
    env = RealFrankaEnv(client, "peg_insert")  # SERL's timing: 1.5 s / 15 poses, 0.6 + 0.5 + 1 + 0.5 s waits
    start = client.request_log()[-1]["i"] + 1
    t0 = time.monotonic()
    _, info = env.reset(seed=0)
    reset_s = time.monotonic() - t0
    mid = client.request_log()[-1]["i"] + 1
    for _ in range(3):
        env.step(np.zeros(6))
    reset_log = client.request_log(since=start)
    reset_log, step_log = reset_log[: mid - start], reset_log[mid - start :]

    assert all(e["code"] == 200 for e in reset_log + step_log)
    assert _commands(reset_log) == SERL_RESET_COMMANDS
    lift = ["getstate"] + ["clearerr", "pose"] * 10 + ["getstate"]
    move = ["getstate"] + ["clearerr", "pose"] * 15 + ["getstate"]
    serl_routes = ["update_param", "close_gripper", "getstate", "clearerr", "pose", "getstate", *lift,
                   "update_param", *move, "update_param", "clearerr", "getstate"]
    assert [e["route"] for e in reset_log] == serl_routes + ["getimage", "getimage"]
    assert reset_s >= 0.6 + 0.5 + 1.0 + 0.5 + 1.5  # SERL's waits, at its pace
    params = [e["body"] for e in reset_log if e["route"] == "update_param"]
    assert params == [COMPLIANCE_PARAM, PRECISION_PARAM, COMPLIANCE_PARAM]  # exactly SERL's bodies
    poses = np.array([e["body"]["arr"] for e in reset_log if e["route"] == "pose"])
    hold, lifted, moved = poses[0], poses[1:11], poses[11:]
    np.testing.assert_allclose(lifted[-1] - hold, [0, 0, 0.1, 0, 0, 0, 0], atol=2e-3)
    for path in (lifted, moved):
        steps = np.diff(path, axis=0)
        np.testing.assert_allclose(steps, np.broadcast_to(steps[0], steps.shape), atol=1e-6)
    goal6 = info["reset_target_pose6"]
    # The target's rx, ry (ours stores SERL's target to 4 decimals: within 5e-5); rz randomised by +-pi/6.
    np.testing.assert_allclose(goal6[3:5], TARGET_POSE[3:5], atol=5e-5)
    assert abs(goal6[5] - TARGET_POSE[5]) <= RANDOM_RZ_RANGE + 5e-5
    np.testing.assert_allclose(moved[-1], np.concatenate([goal6[:3], euler_2_quat(goal6[3:])]), atol=1e-6)
    assert [e["route"] for e in step_log] == ["clearerr", "pose", "getstate", "getimage", "getimage"] * 3
    # The reset closed the gripper on the peg again.
    assert abs(env.last_state.gripper_pos - 2 * client.status()["finger_min"]) < 1e-3  # metres, both fingers
    env.close()
