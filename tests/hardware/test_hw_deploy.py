"""`deploy` end to end against a fake-robot process: a short recorded episode, the spec refusal, bad
arguments, an unreachable robot, Ctrl-C holding the pose, and relocation's forward/backward cycle."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hw_testutil import free_port, save_constant_classifier, save_tiny_policy, start_server

from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.client import URL_FORM, FrankaClient
from symmgrid_mjx.hardware.deploy import main_deploy

DEPLOY = [sys.executable, "-m", "symmgrid_mjx.hardware.deploy"]
ENV = dict(os.environ, JAX_PLATFORMS="cpu",  # the suite's cache for child processes: each deploy compiles the policy
           JAX_COMPILATION_CACHE_DIR=os.environ.get("SYMMGRID_TEST_JAX_CACHE", ""))


# The tests that need no `server` come first: the module's server (started by its first user) simulates in
# real time, about half a core even while idle, so it is not kept running through them.
@pytest.fixture(scope="module")
def server():
    srv = start_server()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    good = save_tiny_policy(root / "good")
    small = save_tiny_policy(root / "small_images", image_size=64)
    return {"good": good, "small": small}


def _deploy(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*DEPLOY, *args], capture_output=True, text=True, timeout=timeout, env=ENV)


@pytest.mark.parametrize("url", ["ftp://x", "http://127.0.0.1:99999/", "http://:5000/", "127.0.0.1:5000"])
def test_deploy_refuses_a_bad_robot_url_in_one_line(url: str, tmp_path, capsys) -> None:
    rc = main_deploy(["--checkpoint", str(tmp_path / "missing"), "--robot", url, "--episodes", "1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"deploy: error: --robot {url!r} is invalid (")
    assert err.rstrip().endswith(f"allowed: {URL_FORM}")


def test_deploy_checks_the_robot_url_before_loading_the_policy() -> None:
    code = ("import sys; from symmgrid_mjx.hardware.deploy import main_deploy; "
            "rc = main_deploy(['--checkpoint', 'x', '--robot', 'http://127.0.0.1:99999/', '--episodes', '1']); "
            "print(rc, sorted(m for m in ('symmgrid_mjx.policy', 'symmgrid_mjx.checkpoint', 'flax', 'orbax') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV)
    assert r.stdout.split() == ["2", "[]"], r.stderr
    # The user's command: one line on stderr, exit 2, no traceback.
    r = subprocess.run([sys.executable, "-m", "symmgrid_mjx", "deploy", "--checkpoint", "x", "--robot", "ftp://x",
                        "--episodes", "1"], capture_output=True, text=True, timeout=120, env=ENV)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("deploy: error: --robot 'ftp://x' is invalid")


def test_deploy_bad_args_and_unreachable_robot(runs, tmp_path, capsys) -> None:
    """In this process (the command's own process is checked above and below): main_deploy is `python -m`'s."""
    def deploy(*args: str) -> tuple[int, str]:
        handler = signal.getsignal(signal.SIGINT)  # deploy installs its Ctrl-C handler before connecting
        try:
            rc = main_deploy(list(args))
        finally:
            signal.signal(signal.SIGINT, handler)
        return rc, capsys.readouterr().err

    rc, err = deploy("--checkpoint", str(runs["good"]), "--robot", "http://127.0.0.1:1/", "--episodes", "0")
    assert rc == 2 and err.strip().count("\n") == 0 and "--episodes 0" in err
    rc, err = deploy("--checkpoint", str(tmp_path / "missing"), "--robot", "http://127.0.0.1:1/", "--episodes", "1")
    assert rc == 2 and "cannot load checkpoint" in err
    cable = save_tiny_policy(tmp_path / "cable", task="cable_route", image_size=32)
    rc, err = deploy("--checkpoint", str(cable), "--robot", "http://127.0.0.1:1/", "--episodes", "1")
    assert rc == 2 and err.strip().count("\n") == 0
    assert err.startswith("deploy: error: --classifier is required for task 'cable_route'"), err
    rc, err = deploy("--checkpoint", str(runs["good"]), "--robot", f"http://127.0.0.1:{free_port()}/",
                     "--episodes", "1", "--timeout", "0.3")
    assert rc == 1
    assert err.strip().splitlines()[-1].startswith("deploy: error: robot http://127.0.0.1:")
    assert "connection refused" in err and "Traceback" not in err


@pytest.mark.slow
def test_deploy_cycles_forward_and_backward_on_relocation(runs, tmp_path) -> None:
    """A reset-free checkpoint: each episode on its direction's tray with that direction's policy, the other
    direction after a success (a classifier that always says success); --direction refused for one policy."""
    srv = start_server("--task", "object_relocation", "--image-size", "32")
    try:
        run = save_tiny_policy(tmp_path / "reloc", task="object_relocation", cameras=("wrist_1", "front"),
                               image_size=32, action_dim=7, directions=True)
        clf = save_constant_classifier(tmp_path / "clf", "object_relocation", 32, ("front",), success=True)
        out = tmp_path / "cycle" / "deploy.jsonl"
        r = _deploy("--checkpoint", str(run), "--robot", srv.url, "--episodes", "3", "--max-steps", "3",
                    "--classifier", str(clf), "--out", str(out))
        assert r.returncode == 0, r.stderr
        recs = [json.loads(x) for x in out.read_text().splitlines()]
        assert [x["direction"] for x in recs] == ["forward", "backward", "forward"]
        assert all(x["success"] and x["steps"] == 1 for x in recs)
        eps = [np.load(out.parent / x["file"]) for x in recs]
        assert eps[0]["reset_pose"][1] > eps[1]["reset_pose"][1] + 0.1  # tray 0's reset y, then tray 1's
    finally:
        srv.stop()
    r = _deploy("--checkpoint", str(runs["good"]), "--robot", "http://127.0.0.1:9/", "--episodes", "1",
                "--direction", "forward")
    assert r.returncode == 2 and "holds one policy" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_deploy_one_short_episode_is_recorded(server: FakeRobotProcess, runs, tmp_path) -> None:
    out = tmp_path / "rec" / "deploy.jsonl"
    r = _deploy("--checkpoint", str(runs["good"]), "--robot", server.url, "--episodes", "1",
                "--max-steps", "5", "--out", str(out))
    assert r.returncode == 0, r.stderr
    lines = out.read_text().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert rec["steps"] == 5 and rec["end"] == "limit" and rec["success"] is False
    assert rec["task"] == "peg_insert"
    assert 0.09 < rec["mean_step_s"] < 0.5
    ep = np.load(out.parent / rec["file"])
    assert ep["obs/state"].shape == (6, 19) and ep["obs/state"].dtype == np.float32
    assert ep["obs/wrist_1"].shape == (6, 128, 128, 3) and ep["obs/wrist_2"].dtype == np.uint8
    assert ep["actions"].shape == (5, 6) and np.all(np.abs(ep["actions"]) <= 1)
    assert ep["rewards"].shape == (5,) and not bool(ep["success"])
    assert ep["commanded_pose"].shape == (5, 7)
    assert not any(p.name.startswith(".") for p in out.parent.iterdir())  # no temp files left


def test_deploy_refuses_a_mismatched_checkpoint(server: FakeRobotProcess, runs, tmp_path) -> None:
    before = FrankaClient(server.url).status()["requests"]
    r = _deploy("--checkpoint", str(runs["small"]), "--robot", server.url, "--episodes", "1", "--image-size", "128",
                "--out", str(tmp_path / "x.jsonl"))  # without --image-size, deploy takes the checkpoint's 64
    assert r.returncode == 2
    err = r.stderr.strip()
    assert "\n" not in err and "policy spec mismatch" in err
    assert "wrist_1 [64, 64, 3]/uint8 != [128, 128, 3]/uint8" in err
    after = FrankaClient(server.url).status()["requests"]
    assert after.get("pose", 0) == before.get("pose", 0)  # the robot was never commanded
    assert not (tmp_path / "x.jsonl").exists()


def test_deploy_ctrl_c_holds_the_pose(server: FakeRobotProcess, runs, tmp_path) -> None:
    client = FrankaClient(server.url)
    out = tmp_path / "sigint.jsonl"
    proc = subprocess.Popen([*DEPLOY, "--checkpoint", str(runs["good"]), "--robot", server.url,
                             "--episodes", "3", "--max-steps", "400", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        def count(route: str) -> int:
            return client.status()["requests"].get(route, 0)

        params0, deadline = count("update_param"), time.monotonic() + 90
        while time.monotonic() < deadline and count("update_param") < params0 + 3:
            time.sleep(0.1)  # reset: COMPLIANCE, PRECISION, move, COMPLIANCE
        poses0 = count("pose")
        while time.monotonic() < deadline and count("pose") < poses0 + 5:
            time.sleep(0.1)  # a few episode steps
        n_grip = {k: client.status()["requests"].get(k, 0) for k in ("open_gripper", "close_gripper")}
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "holding the measured pose" in err and "Traceback" not in err
    rec = json.loads(out.read_text().splitlines()[-1])
    assert rec["end"] == "interrupted" and 3 <= rec["steps"] < 400
    st = client.status()
    np.testing.assert_allclose(st["target"][:3], client.get_state().pose[:3], atol=2e-3)  # holding
    assert {k: st["requests"].get(k, 0) for k in n_grip} == n_grip  # gripper untouched
