"""RealFrankaEnv's reset on a fake-robot process, request for request as SERL's (rail-berkeley/serl cd5f7e7,
serl_robot_infra/franka_env/envs/franka_env.py `reset`, `go_to_rest`, `interpolate_move` and each task's
`go_to_rest`): the task's COMPLIANCE / PRECISION bodies, gripper, hold and lift, the 15-point move to the
goal with SERL's `euler_2_quat` orientation, SERL's waits, a joint reset every N resets, the relocation's
tray (`task_id`) and uncropped front camera, and task parameters from a preset or a JSON file. SERL's waits
run through `FastSleep` (a tenth of each, recorded), so the requests are SERL's and the test is quick."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hw_testutil import FastSleep, start_server
from scipy.spatial.transform import Rotation

from symmgrid_mjx.hardware.cameras import process_frame
from symmgrid_mjx.hardware.client import FrankaClient
from symmgrid_mjx.hardware.real_env import JOINT_RESET_CYCLE, RealFrankaEnv
from symmgrid_mjx.robot import serl

PEG = serl.PEG_INSERT
# SERL's waits in one reset: gripper toggle 0.6 s, hold 0.5 s, 10 lift poses, PRECISION 0.5 s, 15 poses.
LIFT_WAITS, MOVE_WAITS = [0.1] * 10, [0.1] * 15


@pytest.fixture(scope="module")
def server():
    srv = start_server()
    yield srv
    code = srv.stop()
    assert "Traceback" not in srv.stderr_text()
    assert code == 0, srv.stderr_text()[-500:]


@pytest.fixture()
def client(server) -> FrankaClient:
    return FrankaClient(server.url, timeout=5.0)


class FrameCamera:
    """A camera that returns one fixed 640x480 BGR frame."""

    def __init__(self, name: str, frame: np.ndarray) -> None:
        self.name, self.frame = name, frame

    def read(self) -> np.ndarray:
        return self.frame

    def close(self) -> None:
        pass


def serl_reset_routes(gripper: str | None = None, joint_reset: bool = False, images: int = 0) -> list[str]:
    """The routes of one SERL reset (franka_env.py:322-339 through a task's go_to_rest and l.287-320)."""
    hold = [*([gripper] if gripper else []), "getstate", "clearerr", "pose", "getstate"]
    lift = ["getstate", *["clearerr", "pose"] * 10, "getstate"]
    move = ["getstate", *["clearerr", "pose"] * 15, "getstate"]
    return ["update_param", *hold, *lift, "update_param", *(["jointreset"] if joint_reset else []), *move,
            "update_param", "clearerr", "getstate", *["getimage"] * images]


def _reset(env: RealFrankaEnv, **kw) -> tuple[dict, dict, list[dict]]:
    """env.reset(**kw) and the requests it made."""
    start = env.client.request_log()[-1]["i"] + 1
    obs, info = env.reset(**kw)
    return obs, info, env.client.request_log(since=start)


def _bodies(log: list[dict], route: str) -> list:
    return [e["body"] for e in log if e["route"] == route]


def test_reset_makes_serls_requests_waits_and_goal(client: FrankaClient) -> None:
    sleep = FastSleep()
    env = RealFrankaEnv(client, "peg_insert", sleep=sleep)
    _, info, log = _reset(env, seed=3)
    assert [e["route"] for e in log] == serl_reset_routes("close_gripper", images=2)  # the peg held closed
    assert all(e["code"] == 200 for e in log)
    assert sleep.calls == [0.6, 0.5, *LIFT_WAITS, 0.5, *MOVE_WAITS]
    comp, prec = dict(PEG.compliance_param), dict(PEG.precision_param)
    assert _bodies(log, "update_param") == [comp, prec, comp]  # SERL's peg dicts, as they are
    poses = np.array([b["arr"] for b in _bodies(log, "pose")])
    hold, lift, move = poses[0], poses[1:11], poses[11:]
    assert move.shape == (15, 7)
    # The lift: straight up by 0.10 m from the held pose, the orientation kept, in 10 equal steps.
    np.testing.assert_allclose(lift[-1] - hold, [0, 0, PEG.reset_lift, 0, 0, 0, 0], atol=2e-3)
    np.testing.assert_allclose(np.diff(lift, axis=0), np.diff(lift, axis=0)[:1].repeat(9, 0), atol=1e-6)
    # The move: 15 equal steps of all 7 values from the reading to the goal.
    goal7, goal6 = info["reset_target_pose"], info["reset_target_pose6"]
    np.testing.assert_allclose(move[-1], goal7, atol=1e-6)
    np.testing.assert_allclose(np.diff(move, axis=0), np.diff(move, axis=0)[:1].repeat(14, 0), atol=1e-6)
    # The goal: SERL's random reset (xy +-0.05 about the reset pose, the target's Euler angles with rz
    # +-pi/6), oriented by euler_2_quat: as the robot reads it, ry's sign is flipped.
    assert np.all(np.abs(goal6[:2] - np.array(PEG.reset_pose[:2])) <= PEG.random_xy)
    np.testing.assert_allclose(goal6[2:5], [PEG.reset_pose[2], *PEG.target_pose[3:5]], atol=1e-6)
    assert abs(goal6[5] - PEG.target_pose[5]) <= PEG.random_rz
    np.testing.assert_allclose(goal7[3:], np.asarray(serl.serl_reset_quat(goal6[3:])), atol=1e-6)
    euler = Rotation.from_quat(goal7[3:]).as_euler("xyz")
    np.testing.assert_allclose(euler, goal6[3:] * [1, -1, 1], atol=1e-5)
    # No convergence wait: the error of the pose observed is reported, the obs is relative to it.
    assert info["reset_error"][0] == pytest.approx(np.linalg.norm(env.reset_pose7[:3] - goal7[:3]))
    # The arm is on its way (SERL observes without waiting; FastSleep compresses the waits, more so on a loaded host).
    assert info["reset_error"][0] < 0.15 and not info["joint_reset"]
    # The next reset: the gripper is already closed (SERL's binary state): no gripper command, no 0.6 s.
    sleep.calls.clear()
    _, _, log = _reset(env, seed=4)
    assert [e["route"] for e in log] == serl_reset_routes(images=2)
    assert sleep.calls == [0.5, *LIFT_WAITS, 0.5, *MOVE_WAITS]
    env.close()


def test_joint_reset_every_period_and_on_request(client: FrankaClient) -> None:
    """franka_env.py:106, 327-330: the reset counter joint-resets every 200th reset (here every 3rd), after
    PRECISION and before the move; `options={"joint_reset": True}` forces one."""
    assert RealFrankaEnv(client, "peg_insert").joint_reset_period == JOINT_RESET_CYCLE == 200
    sleep = FastSleep()
    env = RealFrankaEnv(client, "peg_insert", joint_reset_period=3, sleep=sleep, randomize_reset=False)
    flags, counts = [], []
    for k in range(4):
        sleep.calls.clear()
        _, info, log = _reset(env, seed=k)
        routes = [e["route"] for e in log]
        flags.append(info["joint_reset"])
        counts.append(env.cycle_count)
        assert routes.count("jointreset") == int(info["joint_reset"])
    assert flags == [False, False, True, False] and counts == [1, 2, 0, 1]
    _, info, log = _reset(env, options={"joint_reset": True})
    assert info["joint_reset"] and env.cycle_count == 2
    routes = [e["route"] for e in log]
    assert routes[: routes.index("jointreset") + 2][-3:] == ["update_param", "jointreset", "getstate"]
    assert routes == serl_reset_routes(joint_reset=True, images=2)
    env.close()


def test_cable_and_relocation_resets_use_their_params_tray_and_cameras(client: FrankaClient) -> None:
    """Per task: COMPLIANCE / PRECISION bodies, lift 0.05 m, gripper (cable closes, bin opens), the bin's
    tray by `task_id` (franka_bin_relocation.py:129-134) and its front camera uncropped (l.82-88)."""
    cable = RealFrankaEnv(client, "cable_route", reward_fn=lambda s: 0.0, sleep=FastSleep())
    _, _, log = _reset(cable, seed=0)
    task = serl.CABLE_ROUTE
    assert [e["route"] for e in log] == serl_reset_routes("close_gripper", images=2)
    assert _bodies(log, "update_param") == [dict(task.compliance_param), dict(task.precision_param),
                                            dict(task.compliance_param)]
    poses = np.array([b["arr"] for b in _bodies(log, "pose")])
    assert poses[10, 2] - poses[0, 2] == pytest.approx(0.05, abs=2e-3)
    cable.close()

    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    cams = {n: FrameCamera(n, frame) for n in ("wrist_1", "front")}
    task = serl.OBJECT_RELOCATION
    env = RealFrankaEnv(client, "object_relocation", reward_fn=lambda s: 0.0, cameras=cams, sleep=FastSleep())
    obs, info, log = _reset(env, seed=0)
    assert [e["route"] for e in log] == serl_reset_routes()  # already open: no gripper command; local cameras
    assert _bodies(log, "update_param")[0] == dict(task.compliance_param) != dict(serl.PEG_INSERT.compliance_param)
    t = np.array(task.target_pose)
    np.testing.assert_allclose(info["reset_target_pose6"], t + [0, 0.1, 0.1, 0, 0, 0], atol=1e-6)  # tray 0
    assert info["task_id"] == 0
    np.testing.assert_array_equal(obs["front"], cv2.resize(frame, (128, 128))[..., ::-1])  # squashed, not cropped
    np.testing.assert_array_equal(obs["wrist_1"], process_frame(frame))  # SERL's [:, 80:560] crop
    assert not np.array_equal(obs["front"], obs["wrist_1"])
    env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))  # close on the object
    _, info, log = _reset(env, options={"task_id": 1})
    assert [e["route"] for e in log] == serl_reset_routes("open_gripper")
    np.testing.assert_allclose(info["reset_target_pose6"], t + [0, -0.1, 0.1, 0, 0, 0], atol=1e-6)  # tray 1
    _, info, _ = _reset(env)  # the tray is kept, as SERL's set_task_id
    assert info["task_id"] == 1 and info["reset_target_pose6"][1] == pytest.approx(t[1] - 0.1, abs=1e-6)
    env.set_task_id(None)  # not SERL's: a random tray each reset
    trays = {round(float(_reset(env, seed=s)[1]["reset_target_pose6"][1] - t[1]), 3) for s in range(6)}
    assert trays == {0.1, -0.1}
    with pytest.raises(ValueError, match=r"^task_id=2 is invalid for object_relocation; allowed: None or 0..1$"):
        env.reset(options={"task_id": 2})
    with pytest.raises(ValueError, match=r"^reset option 'tray' is invalid; allowed: task_id, joint_reset$"):
        env.reset(options={"tray": 1})
    env.close()


def test_task_params_from_a_file_or_preset_drive_the_reset(client: FrankaClient, tmp_path) -> None:
    f = tmp_path / "my_peg.json"
    target = [0.56, 0.02, 0.09, 3.12, 0.01, 0.2]
    reset = [0.57, 0.03, 0.2, 3.12, 0.01, 0.25]  # a recorded reset pose
    f.write_text(json.dumps({"name": "peg_insert", "target_pose": target, "reset_pose": reset}))
    env = RealFrankaEnv(client, "peg_insert", params_file=f, randomize_reset=False, sleep=FastSleep())
    assert env.task.target_pose == tuple(target) and env.task.action_scale == PEG.action_scale
    _, info, _ = _reset(env)
    np.testing.assert_allclose(info["reset_target_pose6"], reset, atol=1e-6)
    np.testing.assert_allclose(info["reset_target_pose"], np.asarray(serl.serl_reset_pose7(np.array(reset))),
                               atol=1e-6)
    env.close()
    fr = serl.get_task_params("peg_insert", "fractalserl")
    env = RealFrankaEnv(client, "peg_insert", params=fr, randomize_reset=False, sleep=FastSleep())
    _, info, log = _reset(env)
    assert _bodies(log, "update_param")[0]["translational_clip_x"] == 0.008  # their FR3 peg compliance
    np.testing.assert_allclose(info["reset_target_pose6"], fr.reset_pose, atol=1e-6)
    assert all(e["code"] == 200 for e in log)
    env.close()
    with pytest.raises(ValueError, match=r"^params and params_file='.*my_peg.json' are both given"):
        RealFrankaEnv(client, "peg_insert", params=fr, params_file=f)
    f.write_text('{"name": "peg_insert", "action_scale": [0.02, 0.1]}')
    with pytest.raises(ValueError, match=r"^task params file '.*': action_scale=\(0.02, 0.1\) is invalid"):
        RealFrankaEnv(client, "peg_insert", params_file=f)
    with pytest.raises(ValueError, match=r"^compliance: unknown parameter \"stiffness\""):
        RealFrankaEnv(client, "peg_insert", compliance={"stiffness": 1.0})
    with pytest.raises(ValueError, match=r"^joint_reset_period=-1 is invalid; allowed: an integer >= 0"):
        RealFrankaEnv(client, "peg_insert", joint_reset_period=-1)
