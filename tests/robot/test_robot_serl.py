"""SERL pose math against SciPy's Rotation, which SERL itself uses."""

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R
from serl_testutil import euler_2_quat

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


# ----------------------------------------------------------------------------------------------
# SERL's reset goal, its euler_2_quat orientation, per-task parameters, the inner box, task-params files.


def test_reset_orientation_is_serls_euler_2_quat_with_ry_flipped() -> None:
    """The quaternion SERL's reset sends, sign included; as the robot reads it (xyzw) it is (rx, -ry, rz)."""
    rng = np.random.default_rng(0)
    eulers = [np.array(p.target_pose[3:]) for pre in serl.TASK_PRESETS.values() for p in pre.values()]
    eulers += list(np.column_stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1.5, 1.5, 200),
                                    rng.uniform(-np.pi, np.pi, 200)]))
    for e in eulers:
        q = np.asarray(serl.serl_reset_quat(e))
        np.testing.assert_allclose(q, euler_2_quat(e), atol=1e-6)  # the very numbers, not just the rotation
        np.testing.assert_allclose(R.from_quat(q).as_matrix(), R.from_euler("xyz", e * [1, -1, 1]).as_matrix(),
                                   atol=1e-5)
    e = np.array(serl.PEG_INSERT.target_pose[3:])
    assert abs(R.from_quat(np.asarray(serl.serl_reset_quat(e))).as_euler("xyz")[1] + e[1]) < 1e-6  # -ry
    # The sim's reset pose6 (through pose6_to_pose7) and the robot's /pose are the same rotation.
    pose6 = np.array(serl.CABLE_ROUTE.reset_pose)
    sim7 = np.asarray(serl.pose6_to_pose7(serl.serl_reset_pose6(pose6)))
    real7 = np.asarray(serl.serl_reset_pose7(pose6))
    np.testing.assert_allclose(sim7[:3], pose6[:3], atol=1e-6)
    np.testing.assert_allclose(R.from_quat(sim7[3:]).as_matrix(), R.from_quat(real7[3:]).as_matrix(), atol=1e-5)
    assert not np.allclose(R.from_quat(real7[3:]).as_matrix(), R.from_euler("xyz", pose6[3:]).as_matrix(), atol=1e-3)


def test_reset_goal_trays_and_randomisation() -> None:
    bin_ = serl.OBJECT_RELOCATION  # franka_bin_relocation.py:129-134: y = target y +- 0.1, z = target z + 0.1
    t = np.array(bin_.target_pose)
    np.testing.assert_allclose(serl.reset_pose6(bin_, 0), t + [0, 0.1, 0.1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(serl.reset_pose6(bin_, 1), t + [0, -0.1, 0.1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(serl.reset_pose6(dataclasses.replace(bin_, task_id=1)), serl.reset_pose6(bin_, 1))
    assert bin_.reset_pose == pytest.approx(tuple(t + [0, 0.1, 0.1, 0, 0, 0])) and not bin_.random_reset
    fr = serl.get_task_params("object_relocation", "fractalserl")  # x and y per tray
    np.testing.assert_allclose(serl.reset_pose6(fr, 1)[:3], [0.575 - 0.05, -0.2, 0.1], atol=1e-6)
    # Randomised: xy offset, and the *target's* Euler angles with rz offset (not the reset pose's).
    peg = dataclasses.replace(serl.PEG_INSERT, reset_pose_override=(0.5, 0.0, 0.3, 3.0, 0.1, 0.5))
    got = np.asarray(serl.reset_pose6(peg, None, [0.01, -0.02], 0.2))
    want = [0.51, -0.02, 0.3, *peg.target_pose[3:5], peg.target_pose[5] + 0.2]
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(serl.reset_pose6(peg), [0.5, 0.0, 0.3, 3.0, 0.1, 0.5], atol=1e-6)  # not random
    with pytest.raises(ValueError, match=r"^task_id=2 is invalid; allowed: None or 0..1$"):
        dataclasses.replace(bin_, task_id=2)


def test_each_task_has_its_serl_controller_params_lift_and_gripper() -> None:
    names = ["translational_stiffness", "translational_damping", "rotational_stiffness", "rotational_damping",
             "translational_Ki", *(f"translational_clip_{a}" for a in ("x", "y", "z", "neg_x", "neg_y", "neg_z")),
             *(f"rotational_clip_{a}" for a in ("x", "y", "z", "neg_x", "neg_y", "neg_z")), "rotational_Ki"]
    peg, cable, bin_ = (dict(p.compliance_param) for p in serl.TASK_PARAMS.values())
    for p in serl.TASK_PARAMS.values():
        assert [k for k, _ in p.compliance_param] == names == [k for k, _ in p.precision_param]  # SERL's order
        prec = dict(p.precision_param)
        comp = dict(p.compliance_param)
        assert (prec["translational_stiffness"], prec["rotational_stiffness"], prec["translational_Ki"]) == (
            3000, 300, 0.1)
        assert (comp["translational_stiffness"], comp["rotational_damping"], comp["rotational_Ki"]) == (2000, 7, 0)
    # peg_env/config.py:56-67, cable_env/config.py:56-67, bin_relocation_env/config.py:55-66
    assert [peg[k] for k in ("translational_clip_x", "translational_clip_z", "rotational_clip_z")] == [
        0.003, 0.01, 0.02]
    assert [cable[k] for k in ("translational_clip_x", "translational_clip_z", "rotational_clip_x",
                               "rotational_clip_z")] == [0.005, 0.005, 0.05, 0.02]
    assert [bin_[k] for k in ("translational_clip_y", "translational_clip_neg_z", "rotational_clip_neg_x")] == [
        0.006, 0.005, 0.05]
    assert [p.reset_lift for p in serl.TASK_PARAMS.values()] == [0.1, 0.05, 0.05]
    assert [p.reset_gripper_cmd for p in serl.TASK_PARAMS.values()] == [-1, -1, 1]  # close, close, open
    assert serl.get_task_params("cable_route", "fractalserl").reset_gripper_cmd == 0  # their reset leaves it
    assert serl.OBJECT_RELOCATION.uncropped_cameras == ("front",) and not serl.PEG_INSERT.uncropped_cameras
    with pytest.raises(ValueError, match=r"^compliance_param: parameter 'translational_stiffness'=nan is not a "
                                         r"finite number; allowed: 0\.\.6000$"):
        dataclasses.replace(serl.PEG_INSERT, compliance_param=(("translational_stiffness", float("nan")),))


def test_relocation_inner_box_stops_a_command_at_its_face() -> None:
    """franka_bin_relocation.py:68-80: a command into the inner box goes only to where the path enters it."""
    task = serl.OBJECT_RELOCATION
    t = np.array(task.target_pose[:3])
    top = t[2] + 0.04
    cur = t + [0.0, 0.0, 0.06]
    cmd = t + [0.0, 0.0, 0.02]  # inside: stopped at the top face, straight below
    np.testing.assert_allclose(serl.clip_inner_box(cmd, cur, task), [t[0], t[1], top], atol=1e-6)
    cur2, cmd2 = t + [0.0, -0.05, 0.02], t + [0.0, 0.0, 0.02]  # from the side: stopped at the y face
    np.testing.assert_allclose(serl.clip_inner_box(cmd2, cur2, task), t + [0.0, -0.03, 0.02], atol=1e-6)
    inside = t + [0.01, 0.0, 0.01]  # from inside the box: stays where it is
    np.testing.assert_allclose(serl.clip_inner_box(t + [0.02, 0.0, 0.0], inside, task), inside, atol=1e-6)
    outside = t + [0.0, 0.05, 0.02]  # outside the box: unchanged
    np.testing.assert_allclose(serl.clip_inner_box(outside, cur, task), outside, atol=1e-7)
    np.testing.assert_allclose(serl.clip_inner_box(cmd, cur, serl.PEG_INSERT), cmd)  # no inner box
    # Through the step rule (EE-frame action; +z is down with the tool pointing down): 5 cm down from 6 cm
    # above the target would end inside the box, so it stops on its top face; from 10 cm it is not clipped.
    def down_from(z: float) -> np.ndarray:
        pose7 = np.asarray(serl.serl_reset_pose7(np.concatenate([t + [0, 0, z], task.target_pose[3:]])))
        return np.asarray(serl.commanded_pose(np.array([0, 0, 1, 0, 0, 0, 0.0]), pose7, task))[:3]

    assert down_from(0.06)[2] == pytest.approx(top, abs=1e-6)
    assert down_from(0.10)[2] == pytest.approx(t[2] + 0.05, abs=1e-4)


def test_fractalserl_preset_and_its_wrapped_angle_reward() -> None:
    fr = serl.get_task_params("object_relocation", "fractalserl")
    assert fr.target_pose == (0.575, 0.0, 0.0, 3.14, 0.0, 0.015) and fr.action_scale == (0.1, 0.2, 1.0)
    assert fr.box_low_offset[:2] == (-0.13, -0.17) and fr.box_high_offset[:2] == (0.13, 0.17)
    assert fr.gripper_penalty == 0.05 and not fr.inner_box_low_offset
    assert serl.get_task_params("object_relocation") is serl.OBJECT_RELOCATION  # "serl" is the default
    peg = serl.get_task_params("peg_insert", "fractalserl")
    seated = np.asarray(serl.pose6_to_pose7(np.array(peg.target_pose)))
    assert float(serl.pose_reward(seated, peg)) == 1.0  # rx = -3.128: wrapped difference
    assert float(serl.pose_reward(seated, dataclasses.replace(peg, angle_error="abs"))) == 0.0  # SERL's |euler|
    with pytest.raises(ValueError, match=r"^unknown task-params preset 'fractal'; allowed: serl, fractalserl$"):
        serl.get_task_params("peg_insert", "fractal")


def test_task_params_file_round_trip(tmp_path) -> None:
    for preset, tasks in serl.TASK_PRESETS.items():
        for p in tasks.values():
            path = serl.save_task_params(p, tmp_path / f"{preset}_{p.name}.json")
            assert serl.load_task_params(path) == p
    # A user's recorded target and reset poses on top of a preset.
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"name": "object_relocation", "preset": "fractalserl", "task_id": 1,
                             "target_pose": [0.6, 0.01, 0.02, 3.14, 0.0, 0.0], "reset_pose": [0.6, 0.0, 0.2, 3.1, 0, 0],
                             "compliance_param": {"translational_clip_x": 0.004}}))
    p = serl.load_task_params(f)
    assert p.target_pose == (0.6, 0.01, 0.02, 3.14, 0.0, 0.0) and p.reset_pose_override == (0.6, 0.0, 0.2, 3.1, 0, 0)
    assert p.task_id == 1 and p.action_scale == (0.1, 0.2, 1.0)  # the rest from the preset
    assert p.reset_pose == pytest.approx((0.6 - 0.05, 0.01 - 0.2, 0.2, 3.1, 0, 0))  # its backward tray
    fr = serl.get_task_params("object_relocation", "fractalserl")
    assert dict(p.compliance_param) == {**dict(fr.compliance_param), "translational_clip_x": 0.004}  # merged
    assert dict(fr.compliance_param)["translational_clip_x"] == 0.006


@pytest.mark.parametrize("text, why", [
    ("{", r"invalid JSON at line 1 column 2: Expecting property name"),
    ('{"name": "peg_insert", "random_xy": NaN}', r"non-finite number NaN; allowed: finite numbers"),
    ("[1, 2]", r"top level is list; allowed: a JSON object with \"name\""),
    ('{"name": "peg_insrt"}', r"unknown task 'peg_insrt'; allowed: cable_route, object_relocation, peg_insert"),
    ('{"name": "peg_insert", "preset": "mine"}', r"unknown task-params preset 'mine'; allowed: serl, fractalserl"),
    ('{"name": "peg_insert", "target": [1]}', r"unknown key 'target'; allowed: preset, reset_pose, name, "),
    ('{"name": "peg_insert", "target_pose": [0.5, 0, 0.1]}', r"target_pose=\(0.5, 0, 0.1\) is invalid; allowed: "
                                                              r"a tuple of 6 finite numbers"),
    ('{"name": "peg_insert", "target_pose": 0.5}', r"target_pose=0.5 is invalid; allowed: a list"),
    ('{"name": "peg_insert", "gripper_closed": 1}', r"gripper_closed=1 is invalid; allowed: true, false"),
    ('{"name": "peg_insert", "reset_pose": [0, 0, "z", 0, 0, 0]}', r"reset_pose_override=.* is invalid"),
    ('{"name": "object_relocation", "task_id": 3}', r"task_id=3 is invalid; allowed: None or 0..1"),
    ('{"name": "peg_insert", "compliance_param": [1]}', r"compliance_param=\[1\] is invalid; allowed: an object"),
    ('{"name": "peg_insert", "precision_param": {"filter_per_ms": 1}}', r"precision_param: unknown parameter "
                                                                       r'"filter_per_ms"; allowed: translational_'),
    ('{"name": "peg_insert", "compliance_param": {"rotational_clip_x": 0.5}}', r"compliance_param: parameter "
                                                                             r"'rotational_clip_x'=0.5 out of range"),
])
def test_bad_task_params_files_are_refused_in_one_line(tmp_path, text: str, why: str) -> None:
    f = tmp_path / "bad.json"
    f.write_text(text)
    with pytest.raises(ValueError, match=rf"^task params file '{f}': {why}") as e:
        serl.load_task_params(f)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match=r"^cannot read task params file '.*nope.json': No such file or directory$"):
        serl.load_task_params(tmp_path / "nope.json")
