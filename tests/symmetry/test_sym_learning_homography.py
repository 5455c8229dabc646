"""`learning_homography`: a real camera's M calibrated on full frames, taken to the learning resolution through
SERL's crop (or none), agrees with the camera model of the cropped / squashed image."""

import numpy as np
import pytest

from symmgrid_mjx.symmetry import (
    camera_plane_homography,
    intrinsics_from_fovy,
    learning_homography,
    mujoco_camera_to_opencv,
    project,
)

XMAT = np.array([[0, -0.70710678, 0.70710678], [1, 0, 0], [0, 0.70710678, 0.70710678]])  # the scene's front
POS = np.array([1.05, 0.05, 0.55])
XY = np.array([[0.5, -0.1], [0.6, 0.2], [0.7, 0.0], [0.45, 0.15]])


def test_centred_crop_then_resize_equals_the_square_camera_of_the_same_fovy():
    r, t = mujoco_camera_to_opencv(POS, XMAT)
    full = camera_plane_homography(intrinsics_from_fovy(45.0, 640, 480), r, t, 0.0)
    square = camera_plane_homography(intrinsics_from_fovy(45.0, 128, 128), r, t, 0.0)
    assert np.allclose(learning_homography(full, (640, 480), 128, cropped=True), square, atol=1e-9)
    # Uncropped: the whole 640x480 frame squashed to 128x128 (u scaled by 0.2, v by 128/480).
    squashed = learning_homography(full, (640, 480), 128, cropped=False)
    q_full, q = project(full, XY), project(squashed, XY)
    assert np.allclose(q, np.c_[(q_full[:, 0] + 0.5) * 0.2 - 0.5, (q_full[:, 1] + 0.5) * 128 / 480 - 0.5])
    with pytest.raises(ValueError, match=r"resolutions \(0, 480\) -> 128 are invalid"):
        learning_homography(full, (0, 480), 128, cropped=True)
