"""SERL pose math against SciPy's Rotation, which SERL itself uses."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from symmgrid_mjx.robot import serl


def _rand_pose7(rng):
    return np.concatenate([rng.uniform(-0.6, 0.6, 3), R.random(random_state=rng).as_quat()])


def test_state_layout_is_serl_sorted_order():
    assert [k for k, _ in serl.STATE_FIELDS] == sorted(k for k, _ in serl.STATE_FIELDS)
    assert serl.STATE_DIM == 19
    assert serl.STATE_SLICES["tcp_pose"] == slice(4, 10)
    assert (serl.TCP_X_INDEX, serl.TCP_Y_INDEX) == (4, 5)


def test_rotations_match_scipy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rot = R.random(random_state=rng)
        q = rot.as_quat()
        np.testing.assert_allclose(serl.quat_xyzw_to_mat(q), rot.as_matrix(), atol=1e-5)
        q2 = np.asarray(serl.mat_to_quat_xyzw(rot.as_matrix()))
        assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-5
        np.testing.assert_allclose(serl.quat_to_euler_xyz(q), rot.as_euler("xyz"), atol=1e-4)
        e = rot.as_euler("xyz")
        np.testing.assert_allclose(serl.euler_xyz_to_mat(e), rot.as_matrix(), atol=1e-5)


def test_relative_pose_and_adjoint_match_serl_formulas():
    rng = np.random.default_rng(1)
    p_reset, p = _rand_pose7(rng), _rand_pose7(rng)

    def hom(pose):
        t = np.eye(4)
        t[:3, :3] = R.from_quat(pose[3:]).as_matrix()
        t[:3, 3] = pose[:3]
        return t

    rel = np.linalg.inv(hom(p_reset)) @ hom(p)
    want = np.concatenate([rel[:3, 3], R.from_matrix(rel[:3, :3]).as_euler("xyz")])
    np.testing.assert_allclose(serl.relative_pose6(p, p_reset), want, atol=1e-5)
    ad = np.asarray(serl.serl_adjoint(p))
    np.testing.assert_allclose(ad[:3, 3:], 0.0)
    np.testing.assert_allclose(np.asarray(serl.serl_adjoint_inv(p)) @ ad, np.eye(6), atol=1e-5)


def test_commanded_pose_follows_serl_step_and_clip():
    task = serl.PEG_INSERT
    cur = np.asarray(serl.pose6_to_pose7(np.array(task.reset_pose)))
    out = np.asarray(serl.commanded_pose(np.zeros(6), cur, task))
    np.testing.assert_allclose(out[:3], cur[:3], atol=1e-6)
    # A huge action is clipped to +-1, then the result to the safety box.
    out = np.asarray(serl.commanded_pose(np.full(6, 50.0), cur, task))
    e = R.from_quat(out[3:]).as_euler("xyz")
    lo, hi = np.array(task.box_low), np.array(task.box_high)
    assert np.all(out[:3] >= lo[:3] - 1e-6) and np.all(out[:3] <= hi[:3] + 1e-6)
    assert lo[3] - 1e-4 <= abs(e[0]) <= hi[3] + 1e-4
    assert np.all(e[1:] >= lo[4:] - 1e-4) and np.all(e[1:] <= hi[4:] + 1e-4)


def test_pose_reward_on_and_off_target():
    task = serl.PEG_INSERT
    seated = np.asarray(serl.pose6_to_pose7(np.array(task.target_pose)))
    assert float(serl.pose_reward(seated, task)) == 1.0
    off = seated.copy()
    off[2] += 0.02
    assert float(serl.pose_reward(off, task)) == 0.0


def test_unknown_task_error_names_value():
    with pytest.raises(ValueError, match="unknown task 'pegg'.*peg_insert"):
        serl.get_task_params("pegg")


def test_gripper_reading_in_the_configured_grippers_units() -> None:
    """franka: the finger-position sum in metres (franka_gripper_server.py); robotiq: gPO 0 open..255 closed."""
    assert serl.PEG_INSERT.gripper == "franka"
    w = 0.08
    np.testing.assert_allclose(serl.gripper_reading(0.02, "franka", w), 0.02, atol=1e-7)  # on the 2 cm peg
    got = [float(serl.gripper_reading(s, "robotiq", w)) for s in (0.08, 0.04, 0.02, 0.0, -0.001, 0.09)]
    assert got == [0.0, 128.0, 191.0, 255.0, 255.0, 0.0]  # round(255 * (1 - s / w)), clipped
    # /move_gripper's 0..255: Franka width = pos / 2550 m (capped), Robotiq rPR = pos; clipped to 0..255.
    assert serl.gripper_command_width(102, "franka", w) == pytest.approx(0.04)
    assert serl.gripper_command_width(300, "franka", w) == w and serl.gripper_command_width(-5, "franka", w) == 0
    assert serl.gripper_command_width(0, "robotiq", w) == w and serl.gripper_command_width(255, "robotiq", w) == 0
    serl.check_gripper_reading(0.02, "franka")
    serl.check_gripper_reading(191.0, "robotiq")
    with pytest.raises(ValueError, match=r"191.0 is outside the franka gripper's range 0..0.1 m"):
        serl.check_gripper_reading(191.0, "franka")
    with pytest.raises(ValueError, match="gripper='panda' is invalid; allowed: franka, robotiq"):
        dataclasses.replace(serl.PEG_INSERT, gripper="panda")
    with pytest.raises(ValueError, match="allowed: franka, robotiq"):
        serl.gripper_reading(0.0, "panda", w)
