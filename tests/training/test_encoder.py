"""Pretrained camera encoders (training/encoder.py): the labels, frames collected from the simulation, pretraining
that learns where a thing is from pixels, the folder's checks, the cache, and a run whose agents start from it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.agents import networks as nets
from symmgrid_mjx.envs import BatchedEnv, EnvConfig, make_env
from symmgrid_mjx.training import encoder, programs
from symmgrid_mjx.training.config import TrainConfig

SIZE, WORLDS = 16, 2
NET = nets.NetworkConfig(image_keys=("wrist_1", "front"), action_dim=7, conv_features=(8, 8), bottleneck_dim=16,
                         num_spatial_blocks=4, conv_lowering="patches")
TINY = encoder.PretrainConfig(frames=8, steps=4, batch_size=4, check_every=2)


@pytest.fixture(scope="module")
def env() -> BatchedEnv:
    return BatchedEnv(make_env(EnvConfig(task="object_relocation", image_size=SIZE, impl="c"), WORLDS))


@pytest.fixture(scope="module")
def folder(env, tmp_path_factory) -> Path:
    return encoder.pretrain_folder(env, NET, tmp_path_factory.mktemp("enc") / "reloc", TINY, progress=False)


def test_labels_are_the_tcp_and_each_point_absolute_and_relative() -> None:
    assert encoder.label_names("object_relocation") == [
        "tcp_x", "tcp_y", "tcp_z", "ball_pos_x", "ball_pos_y", "ball_pos_z",
        "ball_pos_rel_x", "ball_pos_rel_y", "ball_pos_rel_z"]
    info = {"tcp_pose": jnp.asarray([[0.5, 0.1, 0.2, 1, 0, 0, 0], [0.4, 0.0, 0.1, 1, 0, 0, 0]]),
            "ball_pos": jnp.asarray([[0.5, 0.0, 0.06], [0.45, -0.1, 0.06]])}
    y = np.asarray(encoder.labels_of(("ball_pos",), info))
    np.testing.assert_allclose(y[:, :3], info["tcp_pose"][:, :3])
    np.testing.assert_allclose(y[:, 3:6], info["ball_pos"])
    np.testing.assert_allclose(y[:, 6:], info["ball_pos"] - info["tcp_pose"][:, :3], atol=1e-7)


def test_collected_frames_are_labelled_by_the_worlds_state(env) -> None:
    images, labels = encoder.collect(env, 6, seed=3, progress=False)  # 3 steps of 2 worlds
    assert set(images) == {"wrist_1", "front"}
    assert all(v.shape == (6, SIZE, SIZE, 3) and v.dtype == np.uint8 for v in images.values())
    assert labels.shape == (6, 9)
    np.testing.assert_allclose(labels[:, 6:], labels[:, 3:6] - labels[:, :3], atol=1e-6)
    assert np.all(np.abs(labels[:, 5] - 0.062) < 0.01)  # the ball rests on a tray's floor in the first steps
    assert not np.array_equal(labels[0, :3], labels[4, :3])  # world 0 moved between its first and third step


def _squares(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Grey frames with one white 4x4 square; the label is its (row, col)."""
    pos = rng.integers(0, SIZE - 4, (n, 2))
    img = np.full((n, SIZE, SIZE, 3), 60, np.uint8)
    for i, (r, c) in enumerate(pos):
        img[i, r:r + 4, c:c + 4] = 255
    return img, pos.astype(np.float32)


def test_pretraining_learns_where_a_thing_is_from_pixels() -> None:
    img, pos = _squares(600, np.random.default_rng(0))
    net = dataclasses.replace(NET, image_keys=("front",))
    cfg = encoder.PretrainConfig(steps=300, batch_size=32, check_every=300, learning_rate=3e-3)
    params, stats = encoder.pretrain(net, {"front": img}, pos, cfg, augment_pad=0, progress=False)
    assert min(stats["val_r2"]["front"]) > 0.8, stats["val_r2"]
    assert set(params) == {"image_front"} and "trunk" in params["image_front"]
    np.testing.assert_allclose(stats["label_mean"], pos.mean(0), rtol=1e-5)


def test_folder_round_trip_and_one_line_refusals(folder: Path, tmp_path: Path) -> None:
    meta = json.loads((folder / "encoder.json").read_text())
    assert meta["task"] == "object_relocation" and meta["cameras"] == ["wrist_1", "front"]
    names = encoder.label_names("object_relocation")  # less those that stayed fixed in 4 steps (the ball's z)
    assert set(meta["labels"]) <= set(names) and "tcp_x" in meta["labels"]
    assert len(meta["labels"]) == len(meta["validation"]["val_r2"]["front"]) == len(meta["validation"]["label_std"])
    loaded = encoder.load_encoder(folder, "object_relocation", SIZE, NET)
    assert set(loaded) == {"image_wrist_1", "image_front"}
    with pytest.raises(ValueError, match=r"image_size=16 \(the run's: 32\)"):
        encoder.load_encoder(folder, "object_relocation", 32, NET)
    with pytest.raises(ValueError, match=r"conv_features=\[8, 8\] \(the run's: \[8, 8, 8\]\)"):
        encoder.load_encoder(folder, "object_relocation", SIZE, dataclasses.replace(NET, conv_features=(8, 8, 8)))
    with pytest.raises(ValueError, match="task='object_relocation'"):
        encoder.load_encoder(folder, "peg_insert", SIZE, NET)
    with pytest.raises(ValueError, match="cameras="):
        encoder.load_encoder(folder, "object_relocation", SIZE, dataclasses.replace(NET, image_keys=("wrist_2",)))
    with pytest.raises(ValueError, match="encoder.json"):
        encoder.load_encoder(tmp_path, "object_relocation", SIZE, NET)


def test_pretrain_is_cached_per_task_size_cameras_and_network(env, monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setattr(encoder, "CACHE_DIR", tmp_path)
    calls = []
    real = encoder.pretrain_folder
    monkeypatch.setattr(encoder, "pretrain_folder", lambda *a, **k: calls.append(1) or real(*a, **k))
    first, path = encoder.initial_encoder("pretrain", env, NET, progress=False, cfg=TINY)
    again, path2 = encoder.initial_encoder("pretrain", env, NET, progress=False, cfg=TINY)
    assert len(calls) == 1 and path == path2 and Path(path).parent == tmp_path
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    wider = dataclasses.replace(NET, bottleneck_dim=32)
    assert encoder.cache_key("object_relocation", SIZE, wider, TINY) != Path(path).name
    assert encoder.initial_encoder("", env, NET) == (None, "")


def test_a_runs_agents_start_from_the_folder(folder: Path) -> None:
    cfg = TrainConfig().with_overrides({
        "env.task": "object_relocation", "env.image_size": SIZE, "env.impl": "c", "run.num_worlds": WORLDS,
        "run.encoder_weights": str(folder), "agent.network.freeze_trunk": True, "run.demo_capacity": 300,
        "run.online_capacity": 400, "run.env_steps": 100, "run.batch_size": 8,
        **{f"agent.network.{f}": getattr(NET, f) for f in ("conv_features", "bottleneck_dim", "num_spatial_blocks")},
        "agent.network.hidden_dims": (16, 16)})
    setup = programs.make_setup(cfg)
    assert setup.encoder_dir == str(folder)
    ts = jax.jit(lambda rows: programs.init_state(setup, rows))(programs.rows_of(cfg))
    want = encoder.load_encoder(folder, "object_relocation", SIZE, NET)
    assert ts.agent.critic["encoder"]["params"]["image_front"]["trunk"]["conv0"]["kernel"].shape[0] == 2  # 2 policies
    for k, tree in want.items():
        got = ts.agent.critic["encoder"]["params"][k]
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(tree), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.broadcast_to(b, np.shape(a)))
