"""The fake robot's relocation cameras against the env's training images at the same state: a square
`/getimage` is the training image; at 640x480 the front camera is the true 4:3 camera, whose whole frame SERL's
uncropped resize (franka_bin_relocation.py:82-88) turns into about the training image, and the wrist camera
the 4:3 frame whose centred crop does."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from symmgrid_mjx.envs import EnvConfig, registry
from symmgrid_mjx.envs.base import BatchedEnv
from symmgrid_mjx.fake_robot import FakeRobot
from symmgrid_mjx.hardware.cameras import process_frame
from symmgrid_mjx.robot import serl

SIZE = 64
CLOSE_MEAN = 2.0  # grey levels: resampling differences at edges only
APART_MEAN = 5.0  # the other preprocessing (crop vs squash) is this far off


def _mean_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b.astype(int)).mean())


@pytest.mark.slow
def test_640x480_frames_processed_as_serl_match_the_training_images() -> None:
    benv = BatchedEnv(registry.make_env(EnvConfig(task="object_relocation", image_size=SIZE, impl="c"),
                                        num_worlds=1))
    state = benv.reset(jax.random.PRNGKey(3))
    robot = FakeRobot("object_relocation", image_size=SIZE, lockstep=True)
    try:
        d = state.pipeline_state
        robot.set_state(d.qpos[0], d.qvel[0], d.qacc_warmstart[0])
        assert robot.squashed_cameras == serl.OBJECT_RELOCATION.uncropped_cameras == ("front",)
        for cam in ("front", "wrist_1"):
            want = np.asarray(state.obs[cam][0])
            assert want.std() > 5  # not blank
            np.testing.assert_array_equal(robot.render(cam, SIZE, SIZE), want)  # the square: the training image
            frame = np.ascontiguousarray(robot.render(cam, 640, 480)[..., ::-1])  # BGR, as a camera's frame
            crop = cam not in serl.OBJECT_RELOCATION.uncropped_cameras
            assert _mean_diff(process_frame(frame, SIZE, crop=crop), want) < CLOSE_MEAN, cam
            assert _mean_diff(process_frame(frame, SIZE, crop=not crop), want) > APART_MEAN, cam
    finally:
        robot.stop()
