"""Labelled frames from the robot's cameras for the reward classifier, as SERL's collection scripts record them.

`record_frames(env, frames, label)` resets the env, then holds a zero action (the target follows the measured
pose: in compliance mode a person moves the arm by hand) and keeps every observation's classifier-camera
images at 10 Hz, all with the one `label` the command was given ("success" while the person holds the task
solved, "failure" otherwise: one flag per episode). `classifier collect --robot URL` appends them to a dataset
folder in the simulation's format (`reward.save_dataset_part`), so `classifier train` mixes both sources.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from symmgrid_mjx import reward as rw

LABELS = ("success", "failure")


def record_frames(env: Any, frames: int, label: str, cameras: Sequence[str], out: str | Path,
                  progress: bool = True) -> dict[str, Any]:
    """`frames` observations of `env` (a `RealFrankaEnv`) labelled `label`, appended to the dataset `out`."""
    if label not in LABELS:
        raise ValueError(f"--label {label!r} is invalid; allowed: {', '.join(LABELS)}")
    if frames < 1:
        raise ValueError(f"--frames {frames!r} is invalid; allowed: a positive integer")
    from tqdm.auto import tqdm

    obs, _ = env.reset()
    zero = np.zeros(env.action_space.shape, np.float32)
    kept: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    for _ in tqdm(range(frames), desc=f"record {label}", disable=not progress):
        for c in cameras:
            kept[c].append(np.asarray(obs[c], np.uint8))
        obs, _, terminated, truncated, _ = env.step(zero)
        if terminated or truncated:
            obs, _ = env.reset()
    env.hold()
    labels = np.full(frames, 1 if label == "success" else 0, np.uint8)
    meta = {"task": env.task.name, "image_size": env.image_size, "cameras": list(cameras), "source": "robot"}
    rw.save_dataset_part(out, {c: np.stack(v) for c, v in kept.items()}, labels, meta)
    return {**meta, "frames": frames, "label": label}
