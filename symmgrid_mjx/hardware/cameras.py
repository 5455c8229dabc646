"""Camera sources for the robot env and SERL's image preprocessing.

Owns: `process_frame` (SERL's crop `[:, 80:560]` of a 640x480 frame, i.e. the centred square, or none for
the relocation's front camera, resize to 128x128 with cv2's default interpolation, BGR -> RGB),
`OpenCVCamera` (one `cv2.VideoCapture` per device id, e.g. a RealSense's colour stream) and
`RobotImageCamera` (our fake server's `/getimage` route, so the whole stack runs without hardware). Every
source returns raw BGR frames; the env processes them.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

from symmgrid_mjx.hardware.client import FrankaClient


class CameraError(RuntimeError):
    """A camera that cannot be opened or read (one line)."""


class CameraSource(Protocol):
    name: str

    def read(self) -> np.ndarray:
        """One raw (H, W, 3) uint8 BGR frame."""
        ...

    def close(self) -> None: ...


def process_frame(bgr: np.ndarray, size: int = 128, crop: bool = True) -> np.ndarray:
    """SERL's preprocessing: centred square crop (= `[:, 80:560]` for 640x480; franka_env.py:240-247), resize,
    BGR -> RGB. `crop=False`: the whole frame resized (SERL's relocation front camera,
    franka_bin_relocation.py:82-88, squashes 640x480 to the square)."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise CameraError(f"frame has shape {bgr.shape} / {bgr.dtype}; expected (H, W, 3) uint8")
    h, w = bgr.shape[:2]
    if crop and w > h:
        x0 = (w - h) // 2
        bgr = bgr[:, x0 : x0 + h]
    elif crop and h > w:
        y0 = (h - w) // 2
        bgr = bgr[y0 : y0 + w]
    if bgr.shape[:2] != (size, size):
        bgr = cv2.resize(bgr, (size, size))
    return np.ascontiguousarray(bgr[..., ::-1])


class OpenCVCamera:
    """`cv2.VideoCapture(device_id)` at 640x480 (SERL's RealSense colour resolution)."""

    def __init__(self, name: str, device_id: int | str, width: int = 640, height: int = 480) -> None:
        self.name = name
        self.device_id = device_id
        self._cap = cv2.VideoCapture(device_id)
        if not self._cap.isOpened():
            raise CameraError(f"camera {name!r}: cannot open OpenCV device {device_id!r}")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a queued one

    def read(self) -> np.ndarray:
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise CameraError(f"camera {self.name!r}: read from OpenCV device {self.device_id!r} failed")
        return frame

    def close(self) -> None:
        self._cap.release()


class RobotImageCamera:
    """A simulated camera served by the fake robot's `/getimage` route."""

    def __init__(self, name: str, client: FrankaClient) -> None:
        self.name = name
        self.client = client

    def read(self) -> np.ndarray:
        return self.client.get_image(self.name)  # a RobotError names the route and camera

    def close(self) -> None:
        pass
