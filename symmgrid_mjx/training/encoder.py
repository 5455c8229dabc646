"""Camera encoders pretrained in the simulation: our stand-in for SERL's frozen ImageNet ResNet-10, whose weights
are a download this package never makes.

The run's own per-camera encoder (`agents.networks.PixelEncoder` under the run's `NetworkConfig`) learns to read
the task's state off rendered frames: the TCP's position and, for each of the task's `ENCODER_POINTS`
(relocation: the ball), the point in the base frame and relative to the TCP, all standardised. Each camera has
its own linear head, so every camera's features carry what that camera shows. Frames come from the scripted
expert under per-world action noise (the classifier's levels, from demos to near-uniform actions), with
termination off, so they cover grasps, carries, near misses and wandering.

- `collect`: one jitted scan per round of episodes of a `BatchedEnv` (the run's own, so no second render
  context), host arrays out.
- `pretrain`: jitted chunks of Adam steps on the device-resident frames, with the learner's DrQ random shift;
  a held-out split scored as it goes (R^2 per camera and label) behind a progress bar.
- `save_encoder` / `load_encoder`: the folder (`params.msgpack`, then `encoder.json`, whose presence marks a
  complete folder), checked against the run's task, image size, cameras and network shapes.
- `initial_encoder(cfg, batched)`: what `run.encoder_weights` names: nothing (""), a folder, or "pretrain": the folder
  under `runs/encoders/` for this task, image size, cameras and network, pretrained first where missing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from symmgrid_mjx import fileio
from symmgrid_mjx.agents import augment
from symmgrid_mjx.agents import networks as nets
from symmgrid_mjx.envs import BatchedEnv, get_task
from symmgrid_mjx.training.classifier import noisy_expert_step

ENCODER_FORMAT = 1
CACHE_DIR = Path("runs") / "encoders"
PRETRAIN = "pretrain"  # the `run.encoder_weights` value that pretrains (or reuses the cached folder)
# The network fields that shape an encoder's params or features; a loaded encoder must agree on all of them.
SHAPE_FIELDS = ("encoder", "conv_trunk", "conv_features", "resnet_width", "num_spatial_blocks", "bottleneck_dim")


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """How much and how long an encoder is pretrained (the same on every device, so the cache key is too)."""

    frames: int = 16_384  # collected, 10% of them held out
    steps: int = 3000
    batch_size: int = 128
    learning_rate: float = 1e-3
    check_every: int = 500
    seed: int = 0


def label_names(task: str) -> list[str]:
    """The regression targets, in order: TCP xyz, then each `ENCODER_POINTS` entry in xyz and relative xyz."""
    names = [f"tcp_{a}" for a in "xyz"]
    for p in get_task(task).task_cls.ENCODER_POINTS:
        names += [f"{p}_{a}" for a in "xyz"] + [f"{p}_rel_{a}" for a in "xyz"]
    return names


def labels_of(points: tuple[str, ...], info: Mapping[str, jax.Array]) -> jax.Array:
    """(N, D) targets of `label_names` from a batched env's info (privileged entries included)."""
    tcp = info["tcp_pose"][..., :3]
    cols = [tcp]
    for p in points:
        cols += [info[p], info[p] - tcp]
    return jnp.concatenate(cols, -1).astype(jnp.float32)


def collect(batched: BatchedEnv, frames: int, seed: int = 0, progress: bool = True) -> tuple[dict[str, np.ndarray],
                                                                                             np.ndarray]:
    """`frames` labelled frames ({camera: (F, H, W, 3) uint8}, (F, D) float32) from rounds of one expert episode
    per world of `batched` (module doc), each round one jitted `lax.scan` over the episode on the device; a
    reset-free task starts world w on tray w % trays."""
    from tqdm.auto import tqdm

    env = batched.env
    rec = get_task(env.config.task)
    n, horizon = batched.num_worlds, rec.params.max_episode_steps
    trays = jnp.arange(n, dtype=jnp.int32) % rec.params.num_trays if rec.params.num_trays else None
    points = rec.task_cls.ENCODER_POINTS
    per_round = min(horizon, -(-frames // n))  # a short collection stops its episodes early
    expert_step = noisy_expert_step(batched)

    def step(state, key):
        state = expert_step(state, key)
        return state, ({c: state.obs[c] for c in env.cameras}, labels_of(points, state.info))

    @jax.jit
    def episode(key):
        k_reset, k_steps = jax.random.split(key)
        state = batched.reset_worlds(jax.random.split(k_reset, n), trays)
        _, (images, labels) = jax.lax.scan(step, state, jax.random.split(k_steps, per_round))
        return images, labels  # (T, N, ...)

    key = jax.random.PRNGKey(seed)
    images: dict[str, list[np.ndarray]] = {c: [] for c in env.cameras}
    labels: list[np.ndarray] = []
    got, r = 0, 0
    bar = tqdm(total=frames, desc="encoder frames", disable=not progress, leave=False)
    while got < frames:
        im, lab = jax.device_get(episode(jax.random.fold_in(key, r)))
        for c in env.cameras:
            images[c].append(np.asarray(im[c]).reshape((-1,) + im[c].shape[2:]))
        labels.append(np.asarray(lab).reshape(-1, lab.shape[-1]))
        bar.update(min(lab.shape[0] * n, frames - got))
        got += lab.shape[0] * n
        r += 1
    bar.close()
    return {c: np.concatenate(v)[:frames] for c, v in images.items()}, np.concatenate(labels)[:frames]


class _Pretrainer(nn.Module):
    """Each camera's `PixelEncoder` (param names as in `ObservationEncoder`: image_<camera>) -> its own Dense."""

    cfg: nets.NetworkConfig
    num_labels: int

    @nn.compact
    def __call__(self, images: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        out = {}
        for k in self.cfg.image_keys:
            features = nets.PixelEncoder(self.cfg, name=f"image_{k}")(images[k])
            out[k] = nn.Dense(self.num_labels, name=f"head_{k}")(features)
        return out


def pretrain(net: nets.NetworkConfig, images: Mapping[str, np.ndarray], labels: np.ndarray, cfg: PretrainConfig,
             augment_pad: int = 4, progress: bool = True,
             log: Any = None) -> tuple[dict[str, nets.Params], dict[str, Any]]:
    """Train every camera's encoder on (images, labels) (see the module doc). Returns ({"image_<camera>": params},
    stats: the labels' mean and std, and the last check's held-out loss and R^2 per camera and label). `log`: an
    open text file that gets one JSON line per check."""
    from tqdm.auto import tqdm

    net = dataclasses.replace(net, freeze_trunk=False)  # the trunk is what is trained here
    cams = net.image_keys
    n, d = labels.shape
    mean, std = labels.mean(0), np.maximum(labels.std(0), 1e-6)
    y = jnp.asarray((labels - mean) / std, jnp.float32)
    perm = np.random.default_rng(cfg.seed).permutation(n)
    n_val = max(1, n // 10)
    val, tr = jnp.asarray(perm[:n_val]), jnp.asarray(perm[n_val:])
    dev = {c: jnp.asarray(images[c]) for c in cams}
    model = _Pretrainer(net, d)
    k_init, k_train = jax.random.split(jax.random.PRNGKey(cfg.seed))
    params = model.init(k_init, {c: dev[c][:2] for c in cams})
    opt = optax.adam(cfg.learning_rate)

    def loss_fn(p, imgs, target):
        pred = model.apply(p, imgs)
        per = {c: jnp.mean((pred[c] - target) ** 2, 0) for c in cams}  # (D,) per camera
        return sum(jnp.mean(v) for v in per.values()) / len(cams), per

    def chunk(carry, key, steps):
        def one(state, k):
            p, o = state
            k_idx, k_aug = jax.random.split(k)
            idx = tr[jax.random.randint(k_idx, (cfg.batch_size,), 0, tr.shape[0])]
            imgs = augment.augment_observations({c: dev[c][idx] for c in cams}, k_aug, cams, augment_pad)
            (loss, _), g = jax.value_and_grad(loss_fn, has_aux=True)(p, imgs, y[idx])
            upd, o = opt.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss
        carry, losses = jax.lax.scan(one, carry, jax.random.split(key, steps))
        return carry, jnp.mean(losses)

    chunk = jax.jit(chunk, static_argnums=2)

    @jax.jit
    def held_out(p):  # per-label MSE; in chunks of 256 frames (a remainder under 256 is left out) past 256
        def part(idx):
            return loss_fn(p, {c: dev[c][idx] for c in cams}, y[idx])[1]
        if n_val < 256:
            return part(val)
        chunks = val[: n_val // 256 * 256].reshape(-1, 256)
        return jax.tree.map(lambda v: jnp.mean(v, 0), jax.lax.map(part, chunks))

    carry = (params, opt.init(params))
    bar = tqdm(total=cfg.steps, desc="encoder", disable=not progress, leave=False)
    done, last, t0 = 0, {}, time.perf_counter()
    while done < cfg.steps:
        steps = min(cfg.check_every, cfg.steps - done)
        carry, train_loss = chunk(carry, jax.random.fold_in(k_train, done), steps)
        done += steps
        mse = jax.device_get(held_out(carry[0]))  # standardised labels: R^2 = 1 - mse
        last = {"step": done, "wall_s": round(time.perf_counter() - t0, 1), "train_loss": float(train_loss),
                "val_loss": float(np.mean([np.mean(v) for v in mse.values()])),
                "val_r2": {c: [round(1.0 - float(v), 4) for v in mse[c]] for c in cams}}
        if log is not None:
            log.write(json.dumps(last) + "\n")
            log.flush()
        bar.update(steps)
        bar.set_postfix(loss=f"{last['train_loss']:.3f}", val=f"{last['val_loss']:.3f}")
    bar.close()
    enc = {f"image_{c}": jax.device_get(carry[0]["params"][f"image_{c}"]) for c in cams}
    return enc, {"label_mean": mean.tolist(), "label_std": std.tolist(), **last}


# ----------------------------------------------------------------------------------------------
# The folder.


def save_encoder(folder: str | os.PathLike, params: Mapping[str, nets.Params], meta: Mapping[str, Any]) -> Path:
    """Write `params.msgpack`, then `encoder.json` (its presence marks a complete folder)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(folder / "params.msgpack", lambda tmp: nets.save_params(tmp, dict(params)))
    doc = json.dumps({"format": ENCODER_FORMAT, **meta}, indent=1)
    fileio.atomic_write(folder / "encoder.json", lambda tmp: Path(tmp).write_text(doc))
    return folder


def load_encoder(folder: str | os.PathLike, task: str, image_size: int, net: nets.NetworkConfig
                 ) -> dict[str, nets.Params]:
    """{"image_<camera>": params} of the folder for every camera of `net`; ValueError (one line) unless the
    folder is complete and was pretrained for this task, image size, those cameras and `net`'s shapes."""
    meta_path = Path(folder) / "encoder.json"
    if not meta_path.is_file():
        raise ValueError(f"--encoder-weights {str(folder)!r} is invalid; allowed: '', {PRETRAIN!r}, or a folder with "
                         "encoder.json (one a pretraining wrote)")
    meta = json.loads(meta_path.read_text())
    want = {"format": ENCODER_FORMAT, "task": task, "image_size": image_size,
            **_shape_doc(net)}
    bad = [f"{k}={meta.get(k)!r} (the run's: {v!r})" for k, v in want.items() if meta.get(k) != v]
    missing = sorted(set(net.image_keys) - set(meta.get("cameras", [])))
    if missing:
        bad.append(f"cameras={meta.get('cameras')!r} (the run's: {list(net.image_keys)!r})")
    if bad:
        raise ValueError(f"encoder {str(folder)!r} does not fit the run: {'; '.join(bad)}; allowed: an encoder "
                         "pretrained for this task, image size, cameras and network")
    params = nets.load_params(Path(folder) / "params.msgpack")
    return {f"image_{c}": jax.tree.map(np.asarray, params[f"image_{c}"]) for c in net.image_keys}


def _shape_doc(net: nets.NetworkConfig) -> dict[str, Any]:
    """The `SHAPE_FIELDS` of `net`, JSON-ready (tuples as lists): what a saved encoder records and is checked by."""
    return {f: list(v) if isinstance(v := getattr(net, f), tuple) else v for f in SHAPE_FIELDS}


def cache_key(task: str, image_size: int, net: nets.NetworkConfig, cfg: PretrainConfig) -> str:
    """The folder name under `CACHE_DIR` for an encoder pretrained with these settings."""
    doc = {"task": task, "image_size": image_size, "cameras": list(net.image_keys), "format": ENCODER_FORMAT,
           **_shape_doc(net), "pretrain": dataclasses.asdict(cfg)}
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:10]
    return f"{task}_{image_size}px_{digest}"


def pretrain_folder(batched: BatchedEnv, net: nets.NetworkConfig, out: str | os.PathLike,
                    cfg: PretrainConfig = PretrainConfig(), augment_pad: int = 4, progress: bool = True) -> Path:
    """Collect, pretrain and save into `out`, built in a temporary folder beside it and renamed into place (a
    folder another process finished first wins; this one is discarded)."""
    task, size = batched.env.config.task, batched.env.config.image_size
    net = dataclasses.replace(net, image_keys=tuple(batched.env.cameras))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        t0 = time.perf_counter()
        images, labels = collect(batched, cfg.frames, cfg.seed, progress)
        t_collect = time.perf_counter() - t0
        varies = labels.std(0) > 1e-6  # a fixed point (peg's hole) is no target
        labels = labels[:, varies]
        with (tmp / "pretrain_log.jsonl").open("w") as log:
            params, stats = pretrain(net, images, labels, cfg, augment_pad, progress, log)
        names = [n for n, v in zip(label_names(task), varies, strict=True) if v]
        meta = {"task": task, "image_size": size, "cameras": list(net.image_keys), "labels": names,
                **_shape_doc(net), "pretrain": dataclasses.asdict(cfg),
                "num_worlds": batched.num_worlds, "collect_s": round(t_collect, 1),
                "pretrain_s": stats["wall_s"], "validation": stats}
        save_encoder(tmp, params, meta)
        try:
            os.rename(tmp, out)
        except OSError:
            if not (out / "encoder.json").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def initial_encoder(weights: str, batched: BatchedEnv, net: nets.NetworkConfig, augment_pad: int = 4,
                    progress: bool = True, cfg: PretrainConfig = PretrainConfig()
                    ) -> tuple[dict[str, nets.Params] | None, str]:
    """The camera encoders' initial params that `run.encoder_weights` names, and their folder ("" for none):
    "" -> (None, ""); a folder -> its params; "pretrain" -> the cached folder's, pretrained first if missing
    (nothing for a run without cameras)."""
    task, size = batched.env.config.task, batched.env.config.image_size
    net = dataclasses.replace(net, image_keys=tuple(batched.env.cameras))
    if not weights or (weights == PRETRAIN and not net.image_keys):  # a state-only run has nothing to pretrain
        return None, ""
    if not net.image_keys:
        raise ValueError(f"--encoder-weights {weights!r} is invalid without cameras; allowed: '' or {PRETRAIN!r}")
    folder = Path(weights)
    if weights == PRETRAIN:
        folder = CACHE_DIR / cache_key(task, size, net, cfg)
        if not (folder / "encoder.json").is_file():
            pretrain_folder(batched, net, folder, cfg, augment_pad, progress)
    return load_encoder(folder, task, size, net), str(folder)
