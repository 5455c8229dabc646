"""Transcriptions of SERL's own helpers, shared by the tests that check our code against SERL's numbers."""

import numpy as np


def euler_2_quat(xyz: np.ndarray) -> np.ndarray:
    """utils/rotations.py `euler_2_quat`: yaw = pi - rx, R = Rz(yaw) Ry(ry) Rx(rz), then pyquaternion's
    `Quaternion(matrix=R).elements`, which is (w, x, y, z); SERL uses it as xyzw as it stands."""
    yaw, pitch, roll = xyz
    yaw = np.pi - yaw
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0, 0, 1.0]])
    ry = np.array([[np.cos(pitch), 0.0, np.sin(pitch)], [0.0, 1.0, 0.0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rx = np.array([[1.0, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    m = (rz @ ry @ rx).T  # pyquaternion's trace method works on the transpose
    if m[2, 2] < 0:
        if m[0, 0] > m[1, 1]:
            t = 1 + m[0, 0] - m[1, 1] - m[2, 2]
            q = [m[1, 2] - m[2, 1], t, m[0, 1] + m[1, 0], m[2, 0] + m[0, 2]]
        else:
            t = 1 - m[0, 0] + m[1, 1] - m[2, 2]
            q = [m[2, 0] - m[0, 2], m[0, 1] + m[1, 0], t, m[1, 2] + m[2, 1]]
    elif m[0, 0] < -m[1, 1]:
        t = 1 - m[0, 0] - m[1, 1] + m[2, 2]
        q = [m[0, 1] - m[1, 0], m[2, 0] + m[0, 2], m[1, 2] + m[2, 1], t]
    else:
        t = 1 + m[0, 0] + m[1, 1] + m[2, 2]
        q = [t, m[1, 2] - m[2, 1], m[2, 0] - m[0, 2], m[0, 1] - m[1, 0]]
    return np.array(q) * 0.5 / np.sqrt(t)
