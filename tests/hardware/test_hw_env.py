"""RealFrankaEnv on a fake-robot process: obs/action spec, sim/real parity, NaN action, crash mid-episode,
SERL's image preprocessing, SERL's step requests (`/clearerr` before `/pose`), the 10 Hz loop's pacing (in
virtual time) with the observation fetch and a policy's time inside it, and SERL's binary gripper."""

from __future__ import annotations

import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hw_testutil import FastSleep, free_port, save_tiny_policy, start_server

from symmgrid_mjx import policy as pol
from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.cameras import CameraError, OpenCVCamera, process_frame
from symmgrid_mjx.hardware.client import FrankaClient, RobotError
from symmgrid_mjx.hardware.real_env import NonFiniteActionError, RealFrankaEnv, env_spec_dict
from symmgrid_mjx.robot import serl

TASK = serl.PEG_INSERT


# The tests with a server of their own (or none) come first: the module's server (started by its first user)
# simulates in real time, about half a core even while idle, so it is not kept running through them.
@pytest.fixture(scope="module")
def server():
    srv = start_server("--debug", "--image-size", "32")  # mjx.render on CPU: small frames keep the fetch short
    yield srv
    code = srv.stop()
    assert "Traceback" not in srv.stderr_text()
    assert code == 0, srv.stderr_text()[-500:]  # clean shutdown on SIGTERM


@pytest.fixture(scope="module")
def env(server):
    e = RealFrankaEnv(FrankaClient(server.url, timeout=2.0), "peg_insert", sleep=FastSleep())  # SERL's reset, quicker
    yield e
    e.close()


def _batch(x, b: int) -> jnp.ndarray:
    x = jnp.asarray(x, jnp.float32)
    return jnp.broadcast_to(x, (b,) + x.shape)


def test_server_not_running_at_start() -> None:
    t0 = time.monotonic()
    with pytest.raises(RobotError, match=r"/getstate: connection refused .*attempts"):
        RealFrankaEnv(FrankaClient(f"http://127.0.0.1:{free_port()}/", timeout=0.5), "peg_insert")
    assert time.monotonic() - t0 < 5


@pytest.mark.slow  # starts (and kills) a server of its own
def test_server_killed_mid_episode() -> None:
    srv = start_server()
    try:
        e = RealFrankaEnv(FrankaClient(srv.url, timeout=2.0, retries=1), "peg_insert")
        e.reset(seed=0)
        e.step(np.zeros(6))
        srv.kill()
        t0 = time.monotonic()
        with pytest.raises(RobotError, match=r"/clearerr: connection refused"):  # SERL's step: clearerr first
            e.step(np.zeros(6))
        with pytest.raises(RobotError, match=r"/getstate: connection refused"):
            e.hold()
        assert time.monotonic() - t0 < 3
    finally:
        srv.stop()


def test_gripper_reading_is_the_configured_grippers_and_a_mismatch_is_refused() -> None:
    """A Robotiq server (`--gripper robotiq`) reports gPO 0..255: the env configured for it passes the raw
    value into `gripper_pose` as SERL's FrankaEnv does; the Franka-hand default refuses it in one line."""
    import dataclasses

    srv = start_server("--gripper", "robotiq")
    try:
        client = FrankaClient(srv.url, timeout=5.0)
        with pytest.raises(ValueError, match=r"^gripper reading 191.0 is outside the franka gripper's range"):
            RealFrankaEnv(client, "peg_insert")
        e = RealFrankaEnv(client, "peg_insert", params=dataclasses.replace(TASK, gripper="robotiq"),
                          randomize_reset=False, sleep=FastSleep())
        obs, _ = e.reset(seed=0)
        assert obs["state"][serl.STATE_SLICES["gripper_pose"]] == pytest.approx([191.0])  # on the 2 cm peg
        e.close()
    finally:
        assert srv.stop() == 0


def test_observation_and_action_spec_match_the_sim(env: RealFrankaEnv) -> None:
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (6,)
    spec = pol.spec_from_observation(obs, env.action_space.shape[0], "peg_insert")
    pol.check_spec_compatible(spec, env.spec_dict())
    assert env.spec_dict() == env_spec_dict("peg_insert")
    # RelativeFrame: the pose measured at reset is the origin; the reset target was randomised in the box.
    # (How far the arm still is from it depends on the host's load: test_hw_reset bounds it.)
    assert np.abs(obs["state"][serl.STATE_SLICES["tcp_pose"]]).max() < 1e-5
    tgt = serl.quat_to_euler_xyz(jnp.asarray(info["reset_target_pose"][3:]))
    assert abs(info["reset_target_pose"][0] - TASK.reset_pose[0]) <= TASK.random_xy
    assert abs(float(tgt[2]) - TASK.reset_pose[5]) <= TASK.random_rz + 1e-6
    for _ in range(3):  # pushing against the safety box's top: the command stays in the box
        obs, r, term, trunc, info = env.step(np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0]))
        assert info["commanded_pose"][2] <= TASK.box_high[2] + 1e-6 and r == 0.0 and not (term or trunc)
    assert 0.095 <= info["step_s"] < 0.5  # paced to the 10 Hz period
    with pytest.raises(ValueError, match="action shape"):
        env.step(np.zeros(7))


def test_sim_real_parity_state_command_and_policy(env: RealFrankaEnv, tmp_path) -> None:
    """The adapter's numbers equal the batched simulation's path (vmapped, jitted serl functions and
    policy_apply on a batch of worlds) on the same readings and images."""
    env.reset(seed=1)
    prev = env.last_state
    a = np.array([0.4, -0.3, 0.2, 0.5, -0.5, 0.8], np.float32)
    obs, _, _, _, info = env.step(a)
    s, b = env.last_state, 4
    sim_state = jax.jit(jax.vmap(serl.flat_state))(
        _batch(s.pose, b), _batch(s.vel, b), _batch(s.force, b), _batch(s.torque, b),
        _batch(s.gripper_pos, b), _batch(env.reset_pose7, b))
    np.testing.assert_allclose(obs["state"], np.asarray(sim_state[0]), rtol=1e-5, atol=1e-6)
    assert np.abs(obs["state"]).max() > 1e-4  # a non-trivial state
    # The commanded pose, as Env.physics_step computes it (clip(nan_to_num(a)) then commanded_pose).
    def sim_command(a, p):
        return serl.commanded_pose(jnp.clip(jnp.nan_to_num(a), -1, 1), p, TASK)

    sim_cmd = jax.jit(jax.vmap(sim_command))(_batch(a, b), _batch(prev.pose, b))
    np.testing.assert_allclose(info["commanded_pose"], np.asarray(sim_cmd[0]), atol=1e-6)
    # The policy: deploy's Policy on one observation vs policy_apply over a batch of worlds.
    policy = pol.load_policy(save_tiny_policy(tmp_path / "run"))
    rng = np.random.default_rng(0)
    others = {k: (rng.integers(0, 256, (b - 1,) + v.shape, dtype=np.uint8) if v.dtype == np.uint8
                  else rng.normal(size=(b - 1,) + v.shape).astype(np.float32)) for k, v in obs.items()}
    batch = {k: np.concatenate([obs[k][None], others[k]]) for k in obs}
    a_sim = np.asarray(pol.policy_apply_jit(policy.params, batch))
    a_real = policy(obs)
    assert a_real.shape == (6,) and np.all(np.abs(a_real) <= 1)
    np.testing.assert_allclose(a_real, a_sim[0], atol=1e-5)
    assert not np.allclose(a_sim[0], a_sim[1])  # the batch really differs per world


def test_images_follow_serl_crop_and_resize(server: FakeRobotProcess, env: RealFrankaEnv) -> None:
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    want = cv2.resize(frame[:, 80:560], (128, 128))[..., ::-1]
    np.testing.assert_array_equal(process_frame(frame), want)
    # A 640x480 frame of a simulated camera, cropped and resized, matches its direct 128x128 render.
    client = env.client
    _, png = client.request("getimage", {"camera": "wrist_1", "width": 640, "height": 480})
    big = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert big.shape == (480, 640, 3)
    small = process_frame(client.get_image("wrist_1"))
    assert np.abs(process_frame(big).astype(int) - small.astype(int)).mean() < 12
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera("wrist_1", "/nonexistent/video99")


def test_nan_action_is_never_sent(env: RealFrankaEnv) -> None:
    env.reset(seed=2)
    env.step(np.zeros(6))
    before = env.client.status()["requests"]
    with pytest.raises(NonFiniteActionError, match="non-finite action.*nothing sent; holding"):
        env.step(np.array([0.1, np.nan, 0, 0, 0, 0]))
    after = env.client.status()
    assert after["requests"].get("pose_nonfinite", 0) == 0  # no non-finite /pose ever reached the server
    assert after["requests"]["pose"] == before["pose"] + 1  # the hold, and only that
    np.testing.assert_allclose(after["target"][:3], env.last_state.pose[:3], atol=1e-6)
    with pytest.raises(RuntimeError, match="before reset"):  # the episode ended
        env.step(np.zeros(6))
    with pytest.raises(NonFiniteActionError):
        env.reset(seed=3)
        env.step(np.array([np.inf, 0, 0, 0, 0, 0]))
    assert env.nonfinite_actions == 2


def test_step_sends_clearerr_before_pose_as_serl(env: RealFrankaEnv) -> None:
    """FrankaEnv.step: `_send_pos_command` posts /clearerr, then /pose; then /getstate (and the cameras)."""
    env.reset(seed=4)
    start = env.client.request_log()[-1]["i"] + 1
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([0.2, -0.1, 0.0, 0.0, 0.0, 0.1]))
    log = env.client.request_log(since=start)
    assert [e["route"] for e in log] == ["clearerr", "pose", "getstate", "getimage", "getimage"] * 3
    assert all(e["code"] == 200 for e in log)
    np.testing.assert_allclose(log[-4]["body"]["arr"], info["commanded_pose"], atol=1e-9)


class VirtualClock:
    """The env's pacing clock in virtual time: `sleep` advances it, nothing else does, so the loop's timing
    is tested apart from the host's speed (benchmarks/robot_latency.py measures the real round trips)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0
        self.now += seconds


class TimedCamera:
    """A camera whose read takes `wait_s` of the clock's time."""

    def __init__(self, clock: VirtualClock, wait_s: float) -> None:
        self.clock, self.wait_s = clock, wait_s
        self.frame = np.full((480, 640, 3), 90, np.uint8)

    def read(self) -> np.ndarray:
        self.clock.sleep(self.wait_s)
        return self.frame

    def close(self) -> None:
        pass


def test_loop_holds_10_hz_with_the_observation_fetch_and_a_policy(server: FakeRobotProcess) -> None:
    """The period from one observation to the next (what the policy loop runs at) is 1/hz with the
    /getstate + camera fetch and 15 ms of policy inside it; the pose goes out the fetch's estimated
    duration before the period ends; a fetch longer than the period shows as counted overruns, a faster
    one than estimated waits (never faster than 1/hz)."""
    clock = VirtualClock()
    cams = {n: TimedCamera(clock, 0.012) for n in TASK.cameras}
    env = RealFrankaEnv(FrankaClient(server.url, timeout=2.0), "peg_insert", cameras=cams, sleep=FastSleep(),
                        clock=clock)
    sent: list[float] = []
    send_pose = env.client.send_pose
    env.client.send_pose = lambda pose: (sent.append(clock.now), send_pose(pose))[1]
    env.reset(seed=5)

    def run(n: int, policy_s: float = 0.015) -> tuple[np.ndarray, np.ndarray, list[bool]]:
        t_prev, periods, step_s, over = clock.now, [], [], []
        for _ in range(n):
            clock.sleep(policy_s)
            _, _, term, trunc, info = env.step(np.zeros(6))
            periods.append(clock.now - t_prev)
            step_s.append(info["step_s"])
            over.append(info["overrun"])
            t_prev = clock.now
            assert not (term or trunc)
        return np.array(periods), np.array(step_s), over

    n_sent = len(sent)
    periods, step_s, over = run(12)
    np.testing.assert_allclose(periods[1:], 0.1, atol=1e-9)  # the first step starts from reset's fetch
    np.testing.assert_allclose(step_s, periods, atol=1e-9)  # info["step_s"] is that period
    assert not any(over) and env.overruns == 0
    np.testing.assert_allclose(np.diff(sent[n_sent + 1:]), 0.1, atol=1e-9)  # a command every 0.1 s
    assert env.fetch_estimate_s() == pytest.approx(0.024)
    # A faster fetch than estimated waits for the period's end.
    for c in cams.values():
        c.wait_s = 0.002
    periods, _, over = run(3)
    np.testing.assert_allclose(periods, 0.1, atol=1e-9)
    assert not any(over)
    # A fetch of 2 x 70 ms cannot fit 0.1 s: every step overruns, counted, and the loop runs at the fetch's pace.
    for c in cams.values():
        c.wait_s = 0.07
    periods, step_s, over = run(6)
    assert all(over) and env.overruns == 6
    np.testing.assert_allclose(periods[-1], 0.015 + 0.14, atol=1e-9)  # policy + fetch, no wait
    env.close()


def test_relocation_binary_gripper_semantics(server: FakeRobotProcess) -> None:
    """7-D task: +-0.5 thresholds, a command only when SERL's binary state changes (open at start), -0.1
    per toggle; the toggle blocks (no /pose meanwhile) and comes before the pose, as SERL's step."""
    client = FrankaClient(server.url, timeout=2.0)
    e = RealFrankaEnv(client, "object_relocation", reward_fn=lambda s: 0.0, gripper_sleep_s=0.4,
                      randomize_reset=False)
    e.reset(seed=0)
    n0 = client.status()["requests"]
    start = client.request_log()[-1]["i"] + 1
    _, r_keep, _, _, i1 = e.step(np.array([0, 0, 0, 0, 0, 0, 0.9]))  # already open: nothing sent
    _, r_close, _, _, i2 = e.step(np.array([0, 0, 0, 0, 0, 0, -0.6]))
    _, r_mid, _, _, i3 = e.step(np.array([0, 0, 0, 0, 0, 0, -0.4]))
    _, r_open, _, _, i4 = e.step(np.array([0, 0, 0, 0, 0, 0, 0.6]))
    n1 = client.status()["requests"]
    assert not i1["gripper_toggled"] and i2["gripper_toggled"] and not i3["gripper_toggled"]
    assert i4["gripper_toggled"] and not e.gripper_closed
    assert (r_keep, r_close, r_mid, r_open) == pytest.approx((0.0, -0.1, 0.0, -0.1))
    assert n1.get("open_gripper", 0) - n0.get("open_gripper", 0) == 1
    assert n1.get("close_gripper", 0) - n0.get("close_gripper", 0) == 1
    log = [x for x in client.request_log(since=start) if x["route"] in ("close_gripper", "clearerr", "pose")]
    i = [x["route"] for x in log].index("close_gripper")
    assert [x["route"] for x in log[i : i + 3]] == ["close_gripper", "clearerr", "pose"]
    assert log[i + 1]["t"] - log[i]["t"] >= 0.4  # SERL sleeps after the gripper command
    assert not i2["overrun"] and i2["step_s"] > 0.4  # a gripper wait is not an overrun
    client.joint_reset()


def test_reward_fn_sees_the_observation_the_step_returns(server) -> None:
    """SERL's classifier wrapper calls reward_func(obs) on the step's observation; a reward of 1 ends the episode."""
    seen = []

    def reward_fn(obs):
        seen.append({k: v.copy() for k, v in obs.items()})
        return float(len(seen) >= 2)

    e = RealFrankaEnv(FrankaClient(server.url, timeout=2.0), "peg_insert", reward_fn=reward_fn, sleep=FastSleep())
    try:
        e.reset(seed=0)
        zero = np.zeros(6, np.float32)
        obs, r, term, _, _ = e.step(zero)
        assert (r, term) == (0.0, False)
        for k in ("state", "wrist_1", "wrist_2"):
            np.testing.assert_array_equal(seen[0][k], obs[k])
        obs, r, term, _, info = e.step(zero)
        assert (r, term, info["success"]) == (1.0, True, True)
    finally:
        e.close()


def test_classifier_collect_records_labelled_robot_frames(env: RealFrankaEnv, tmp_path) -> None:
    from symmgrid_mjx import reward as rw
    from symmgrid_mjx.hardware.collect import record_frames

    record_frames(env, 3, "success", ("wrist_1", "wrist_2"), tmp_path, progress=False)
    record_frames(env, 2, "failure", ("wrist_1", "wrist_2"), tmp_path, progress=False)
    images, labels, meta = rw.load_dataset(tmp_path)
    assert labels.tolist() == [1, 1, 1, 0, 0]
    assert images["wrist_1"].shape == (5, 128, 128, 3) and images["wrist_1"].dtype == np.uint8
    assert meta["task"] == "peg_insert" and [p["source"] for p in meta["parts"]] == ["robot", "robot"]
    with pytest.raises(ValueError, match="--label 'yes' is invalid; allowed: success, failure"):
        record_frames(env, 1, "yes", ("wrist_1",), tmp_path, progress=False)
