"""Encoders: ResNet-10 variant forward, PatchConv = nn.Conv (alone and as the "patches" lowering of whole
encoders), the patch4 trunk's map size, weights file save/load round trip, shape-mismatch refusal."""

from __future__ import annotations

from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.agents import networks as nets

CFG = nets.NetworkConfig(image_keys=("wrist_1",), encoder="resnet10", resnet_width=8, bottleneck_dim=16,
                         proprio_latent_dim=8)
OBS = {"wrist_1": jnp.zeros((2, 32, 32, 3), jnp.uint8), "state": jnp.zeros((2, 19))}
SHAPES = jax.eval_shape(lambda: nets.ObservationEncoder(CFG).init(jax.random.PRNGKey(0), OBS))


def INIT(seed: int) -> dict:  # noqa: N802  random params of the right shapes, without compiling an init
    r = np.random.default_rng(seed)
    return jax.tree.map(lambda s: (0.1 * r.normal(size=s.shape)).astype(s.dtype), SHAPES)


def test_resnet_encoder_forward_shape() -> None:
    params = INIT(0)
    emb = jax.jit(nets.encode, static_argnums=0)(CFG, params, OBS)
    assert emb.shape == (2, 16 + 8) and emb.dtype == jnp.float32
    assert "block3" in params["params"]["image_wrist_1"]["trunk"]


@pytest.mark.parametrize("ext", ["npz", "msgpack"])
def test_trunk_weights_round_trip(tmp_path: Path, ext: str) -> None:
    src, dst = INIT(1), INIT(2)
    trunk = src["params"]["image_wrist_1"]["trunk"]
    path = tmp_path / f"resnet10.{ext}"
    nets.save_params(path, {"params": trunk})
    loaded = nets.load_trunk_weights(dst, path)
    for a, b in zip(jax.tree.leaves(trunk), jax.tree.leaves(loaded["params"]["image_wrist_1"]["trunk"]),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    # everything outside the trunk is untouched
    np.testing.assert_array_equal(loaded["params"]["proprio"]["kernel"], dst["params"]["proprio"]["kernel"])
    assert jax.tree.structure(loaded) == jax.tree.structure(dst)


def test_trunk_weights_shape_mismatch_refused(tmp_path: Path) -> None:
    trunk = INIT(3)["params"]["image_wrist_1"]["trunk"]
    trunk["block3"]["conv2"]["kernel"] = np.zeros((3, 3, 64, 65), np.float32)  # a wider layer
    path = tmp_path / "wide.npz"
    nets.save_params(path, trunk)
    with pytest.raises(ValueError, match="shape"):
        nets.load_trunk_weights(INIT(0), path)
    with pytest.raises(ValueError, match="extension"):
        nets.save_params(tmp_path / "w.pkl", {})


def _same_params_and_outputs(conv: nn.Module, other: nn.Module, x: jax.Array, atol: float):
    """`other` (a lowering of `conv`) has the same params (tree, names, shapes, init) and, with non-zero
    params, the same outputs; returns those params and conv's output."""
    p = jax.jit(conv.init)(jax.random.PRNGKey(1), x)  # jitted: op by op, each slice compiles on its own
    p2 = jax.jit(other.init)(jax.random.PRNGKey(1), x)
    assert jax.tree.structure(p) == jax.tree.structure(p2)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(p2), strict=True):
        np.testing.assert_array_equal(a, b)
    p = jax.tree.map(lambda v: v + 0.1, p)  # non-zero bias too
    want = jax.jit(conv.apply)(p, x)
    got = jax.jit(other.apply)(p, x)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=atol)
    return p, want


@pytest.mark.parametrize("size,k,stride,padding", [
    (9, 3, 2, "SAME"), (8, 3, 1, "SAME"), (11, 7, 2, ((3, 3), (3, 3))),
    # kernel = stride: exact tiling takes the reshape path; SAME padding or a cropped edge must not
    (16, 4, 4, "SAME"), (14, 4, 4, "SAME"), (15, 4, 4, ((0, 0), (0, 0))),
])
def test_patch_conv_equals_lax_conv(size: int, k: int, stride: int, padding: object) -> None:
    """PatchConv is nn.Conv lowered differently: same params (names, shapes, init) and same outputs,
    on the strided-slice path and on the patchify (one reshape) path."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, size, size, 3)), jnp.float32)
    conv = nn.Conv(5, (k, k), (stride, stride), padding=padding)
    _same_params_and_outputs(conv, nets.PatchConv(5, (k, k), (stride, stride), padding=padding), x, atol=1e-5)


@pytest.mark.parametrize("encoder,size,trunk,features", [
    ("conv", 16, "default", (8, 8)), ("conv", 15, "default", (8, 8)), ("conv", 32, "patch4", (8, 8, 8, 8)),
    ("resnet10", 17, "default", (8,)),
], ids=["conv16", "conv15", "patch4", "resnet10"])
def test_patches_lowering_is_the_same_encoder(encoder: str, size: int, trunk: str, features: tuple) -> None:
    """conv_lowering="patches": the same param tree, embedding and encoder gradients as lax.conv ("xla")."""
    import dataclasses

    r = np.random.default_rng(1)
    obs = {"wrist_1": r.integers(0, 256, (2, size, size, 3), dtype=np.uint8), "state": r.normal(size=(2, 19))}
    base = nets.NetworkConfig(image_keys=("wrist_1",), encoder=encoder, resnet_width=8, conv_trunk=trunk,
                              conv_features=features, bottleneck_dim=16, proprio_latent_dim=8)
    patches = dataclasses.replace(base, conv_lowering="patches")
    shapes = jax.eval_shape(lambda: nets.ObservationEncoder(base).init(jax.random.PRNGKey(0), obs))
    assert jax.eval_shape(nets.ObservationEncoder(patches).init, jax.random.PRNGKey(0), obs) == shapes
    params = jax.tree.map(lambda s: (0.1 * r.normal(size=s.shape)).astype(s.dtype), shapes)  # no compiled init

    def grads(cfg: nets.NetworkConfig):  # jitted: op by op, the ResNet's gradients take seconds per lowering
        def f(p):
            emb = nets.encode(cfg, p, obs)
            return jnp.sum(emb * jnp.arange(24.0)), emb

        (_, emb), g = jax.jit(jax.value_and_grad(f, has_aux=True))(params)
        return emb, g

    (want, g_want), (got, g_got) = grads(base), grads(patches)
    np.testing.assert_allclose(got, want, atol=2e-5)
    for a, b in zip(jax.tree.leaves(g_want), jax.tree.leaves(g_got), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * float(np.abs(a).max()) + 1e-6)


def test_patch4_trunk_keeps_the_default_map_size() -> None:
    """conv_trunk="patch4" (kernels 4, 3, 3, 3, strides 4, 2, 2, 1): the default trunk's final map size from
    a 4x4/4 patch stem (checked through the spatial-embedding kernel's shape)."""
    obs = {"wrist_1": jnp.zeros((2, 32, 32, 3), jnp.uint8), "state": jnp.zeros((2, 19))}
    base = nets.NetworkConfig(image_keys=("wrist_1",), conv_features=(8, 8, 8, 8), bottleneck_dim=16,
                              proprio_latent_dim=8)
    patch = nets.NetworkConfig(**{**base.__dict__, "conv_trunk": "patch4"})

    def trunk(cfg: nets.NetworkConfig) -> dict:
        return jax.eval_shape(nets.ObservationEncoder(cfg).init, jax.random.PRNGKey(0), obs)["params"]["image_wrist_1"]

    assert trunk(patch)["spatial"]["kernel"].shape == trunk(base)["spatial"]["kernel"].shape == (2, 2, 8, 8)
    assert trunk(patch)["trunk"]["conv0"]["kernel"].shape == (4, 4, 3, 8)
    assert trunk(base)["trunk"]["conv0"]["kernel"].shape == (3, 3, 3, 8)


def test_pretrained_camera_encoders_replace_only_their_cameras() -> None:
    cur, new = INIT(4), INIT(5)
    out = nets.replace_camera_encoders(cur, {"image_wrist_1": new["params"]["image_wrist_1"]})
    for a, b in zip(jax.tree.leaves(out["params"]["image_wrist_1"]), jax.tree.leaves(new["params"]["image_wrist_1"]),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(out["params"]["proprio"]["kernel"], cur["params"]["proprio"]["kernel"])
    np.testing.assert_array_equal(cur["params"]["image_wrist_1"]["norm"]["scale"],
                                  INIT(4)["params"]["image_wrist_1"]["norm"]["scale"])  # the input is not mutated
    wide = jax.tree.map(np.copy, new["params"]["image_wrist_1"])
    wide["bottleneck"]["kernel"] = np.zeros((3, 17), np.float32)
    with pytest.raises(ValueError, match="bottleneck/kernel: shape"):
        nets.replace_camera_encoders(cur, {"image_wrist_1": wide})
    with pytest.raises(ValueError, match="'image_front' is invalid"):
        nets.replace_camera_encoders(cur, {"image_front": wide})
