"""The learned reward both the simulation and the robot use: labelled image datasets, classifier files, and
the one function that turns images into a reward.

Owns:
- `save_dataset_part` / `load_dataset`: a folder of labelled frames (`dataset.json` + `part_NNN.npz`, each
  written atomically, so a collection that is cut short keeps every part it finished). `classifier collect`
  writes it from the simulation or the robot; `classifier train` reads it.
- `ClassifierSpec` and `save_classifier` / `load_classifier`: a classifier folder (`classifier.json`: task,
  cameras, image size, network, threshold, training metrics; `params.msgpack`).
- `classifier_success(clf, images)`: pure, jittable, batched: {camera: (N, H, W, 3) uint8} -> (N,) in {0, 1}.
  The training env calls it inside its jitted step; `RewardClassifier` calls it (jitted) on the robot's images.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx import fileio
from symmgrid_mjx.agents import classifier as clf_lib
from symmgrid_mjx.agents import networks as nets

DATASET_FORMAT = 1
CLASSIFIER_FORMAT = 1
REWARDS = ("privileged", "classifier")


# ----------------------------------------------------------------------------------------------
# Labelled frames on disk.

def save_dataset_part(folder: str | os.PathLike, images: Mapping[str, np.ndarray], labels: np.ndarray,
                      meta: Mapping[str, Any]) -> Path:
    """Append one part ({camera: (n, H, W, 3) uint8}, labels (n,) in {0, 1}) to the dataset in `folder`;
    `meta` (task, image_size, cameras, source, ...) must agree with the parts already there."""
    folder = Path(folder)
    labels = np.asarray(labels, np.uint8)
    cams = tuple(meta["cameras"])
    if set(images) != set(cams) or any(images[c].shape[0] != labels.shape[0] for c in cams):
        raise ValueError(f"dataset part with cameras {sorted(images)} is invalid; allowed: {list(cams)}, each with "
                         f"{labels.shape[0]} frames")
    head = folder / "dataset.json"
    if head.is_file():
        old = json.loads(head.read_text())
        for k in ("task", "image_size", "cameras"):
            if old[k] != (list(cams) if k == "cameras" else meta[k]):
                raise ValueError(f"{k}={meta[k]!r} is invalid for the dataset in {str(folder)!r}; allowed: {old[k]!r}")
        parts = old["parts"]
    else:
        parts = []
    name = f"part_{len(parts):03d}.npz"
    fileio.atomic_write_npz(folder / name, {**{f"image_{c}": np.asarray(images[c], np.uint8) for c in cams},
                                            "labels": labels})
    parts.append({"file": name, "frames": int(labels.shape[0]), "positives": int(labels.sum()),
                  "source": meta.get("source", "sim")})
    info = {"format": DATASET_FORMAT, **{k: v for k, v in meta.items() if k != "cameras"}, "cameras": list(cams),
            "parts": parts, "frames": sum(p["frames"] for p in parts),
            "positives": sum(p["positives"] for p in parts)}
    fileio.atomic_write(head, lambda tmp: Path(tmp).write_text(json.dumps(info, indent=1)))
    return folder


def load_dataset(folder: str | os.PathLike) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, Any]]:
    """({camera: (N, H, W, 3) uint8}, labels (N,) uint8, meta) of every part in `folder`."""
    folder = Path(folder)
    head = folder / "dataset.json"
    if not head.is_file():
        raise ValueError(f"--data {str(folder)!r} is invalid; allowed: a folder written by `classifier collect` "
                         "(with dataset.json)")
    meta = json.loads(head.read_text())
    images: dict[str, list] = {c: [] for c in meta["cameras"]}
    labels = []
    for part in meta["parts"]:
        with np.load(folder / part["file"]) as z:
            for c in meta["cameras"]:
                images[c].append(z[f"image_{c}"])
            labels.append(z["labels"])
    return {c: np.concatenate(v) for c, v in images.items()}, np.concatenate(labels), meta


# ----------------------------------------------------------------------------------------------
# Classifier files.

@dataclasses.dataclass(frozen=True)
class ClassifierSpec:
    """What a classifier was trained for: the task, its cameras at one image size, and its network."""

    task: str
    image_size: int
    config: clf_lib.ClassifierConfig

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.config.cameras

    def to_dict(self) -> dict[str, Any]:
        return {"format": CLASSIFIER_FORMAT, "task": self.task, "image_size": self.image_size,
                "cameras": list(self.cameras), "threshold": clf_lib.THRESHOLD, "config": self.config.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ClassifierSpec:
        return cls(task=d["task"], image_size=int(d["image_size"]),
                   config=clf_lib.ClassifierConfig.from_dict(d["config"]))

    def check_compatible(self, task: str, image_size: int, cameras: tuple[str, ...], where: str = "") -> None:
        """One-line error unless this classifier can reward `task` with these cameras at `image_size`."""
        missing = [c for c in self.cameras if c not in cameras]
        if self.task != task or self.image_size != image_size or missing:
            raise ValueError(f"classifier {where or 'file'} is for {self.task} at {self.image_size}^2 with cameras "
                             f"{','.join(self.cameras)}; invalid for {task} at {image_size}^2 with cameras "
                             f"{','.join(cameras) or 'none'}; allowed: a classifier trained for this task, size and "
                             "cameras")


@dataclasses.dataclass(frozen=True, eq=False)
class Classifier:
    """A loaded classifier: its spec and params (device arrays)."""

    spec: ClassifierSpec
    params: nets.Params


def save_classifier(folder: str | os.PathLike, spec: ClassifierSpec, params: nets.Params,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write `params.msgpack`, then `classifier.json` (its presence marks a complete folder)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(folder / "params.msgpack", lambda tmp: nets.save_params(tmp, params))  # tmp keeps the suffix
    doc = {**spec.to_dict(), **(dict(extra) if extra else {})}
    fileio.atomic_write(folder / "classifier.json", lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=1)))
    return folder


def read_classifier_meta(folder: str | os.PathLike) -> dict[str, Any]:
    path = Path(folder) / "classifier.json"
    if not path.is_file():
        raise ValueError(f"--classifier {str(folder)!r} is invalid; allowed: a folder written by `classifier train` "
                         "(with classifier.json)")
    return json.loads(path.read_text())


def load_classifier(folder: str | os.PathLike) -> Classifier:
    meta = read_classifier_meta(folder)
    if meta.get("format") != CLASSIFIER_FORMAT:
        raise ValueError(f"classifier format {meta.get('format')!r} in {str(folder)!r} is invalid; allowed: "
                         f"{CLASSIFIER_FORMAT}")
    params = jax.tree.map(jnp.asarray, nets.load_params(Path(folder) / "params.msgpack"))
    return Classifier(ClassifierSpec.from_dict(meta), params)


# ----------------------------------------------------------------------------------------------
# The reward.

def classifier_success(clf: Classifier, images: Mapping[str, jax.Array]) -> jax.Array:
    """(N,) float32 in {0, 1}: sigmoid(logit) >= 0.5 for a batch of frames ({camera: (N, H, W, 3) uint8})."""
    return clf_lib.success(clf.spec.config, clf.params, images)


class RewardClassifier:
    """Host side, for the robot: `clf(obs)` -> 0.0 or 1.0 for one observation (the env's image entries at the
    classifier's size; SERL's horizon-1 axis accepted), through the same jitted `classifier_success`."""

    def __init__(self, clf: Classifier) -> None:
        self.clf = clf
        self._fn = jax.jit(lambda params, imgs: clf_lib.success(clf.spec.config, params, imgs))

    def __call__(self, obs: Mapping[str, Any]) -> float:
        imgs = {}
        for c in self.clf.spec.cameras:
            x = np.asarray(obs[c])
            if x.ndim == 4 and x.shape[0] == 1:
                x = x[0]
            if x.shape != (self.clf.spec.image_size,) * 2 + (3,):
                raise ValueError(f"image {c!r} of shape {x.shape} is invalid; allowed: "
                                 f"({self.clf.spec.image_size}, {self.clf.spec.image_size}, 3)")
            imgs[c] = x[None]
        return float(self._fn(self.clf.params, imgs)[0])
