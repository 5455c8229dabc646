"""Encoders: ResNet-10 variant forward, stacked = per-camera encoding, patch- and space-to-depth-lowered convs =
lax convs, weights file save/load round trip, shape-mismatch refusal."""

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


def test_stacked_camera_batching_is_the_same_function() -> None:
    """One vmapped conv stack for both cameras gives the per-camera embedding and gradients."""
    import dataclasses

    per = nets.NetworkConfig(conv_features=(8, 8), conv_strides=(2, 2), bottleneck_dim=16, proprio_latent_dim=8,
                             camera_batching="per_camera")
    stacked = dataclasses.replace(per, camera_batching="stacked")
    r = np.random.default_rng(0)
    obs = {"wrist_1": r.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8),
           "wrist_2": r.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8),
           "state": r.normal(size=(3, 19)).astype(np.float32)}
    shapes = jax.eval_shape(nets.ObservationEncoder(per).init, jax.random.PRNGKey(0), obs)
    params = jax.tree.map(lambda s: (0.1 * r.normal(size=s.shape)).astype(s.dtype), shapes)  # no compiled init

    def grads(cfg: nets.NetworkConfig):  # jitted: op by op, the conv gradients take many seconds
        f = lambda p: jnp.sum(nets.encode(cfg, p, obs) * jnp.arange(40.0))  # noqa: E731
        return jax.jit(lambda p: (nets.encode(cfg, p, obs), jax.grad(f)(p)))(params)

    (e_per, g_per), (e_st, g_st) = grads(per), grads(stacked)
    assert e_per.shape == (3, 16 * 2 + 8)
    np.testing.assert_allclose(e_st, e_per, atol=1e-5)
    # the two cameras' encoders differ, so swapping their params must change the stacked output
    swapped = jax.tree.map(lambda x: x, params)
    p = swapped["params"]
    p["image_wrist_1"], p["image_wrist_2"] = p["image_wrist_2"], p["image_wrist_1"]
    assert not np.allclose(jax.jit(lambda q: nets.encode(stacked, q, obs))(swapped), e_per, atol=1e-3)
    for a, b in zip(jax.tree.leaves(g_per), jax.tree.leaves(g_st), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * float(np.abs(a).max()) + 1e-6)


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


@pytest.mark.parametrize("size,k,padding", [
    (16, 3, "SAME"), (15, 3, "SAME"), (8, 2, "VALID"), (17, 7, ((3, 3), (3, 3))), (12, 7, ((3, 3), (3, 3))),
    (9, 5, ((1, 0), (2, 1))),
])
def test_s2d_conv_equals_lax_conv(size: int, k: int, padding: object) -> None:
    """S2DConv is a stride-2 nn.Conv lowered as space-to-depth + a stride-1 conv: same params, outputs and
    kernel/bias gradients, for even and odd sizes (odd: one padded row/col) and any padding."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, size, size + 1, 3)), jnp.float32)
    conv = nn.Conv(5, (k, k), (2, 2), padding=padding)
    s2d = nets.S2DConv(5, (k, k), (2, 2), padding=padding)
    p, want = _same_params_and_outputs(conv, s2d, x, atol=2e-5)
    w = jnp.cos(want)  # a fixed, non-uniform cotangent
    g_want = jax.jit(jax.grad(lambda q: jnp.sum(conv.apply(q, x) * w)))(p)
    g_got = jax.jit(jax.grad(lambda q: jnp.sum(s2d.apply(q, x) * w)))(p)
    for a, b in zip(jax.tree.leaves(g_want), jax.tree.leaves(g_got), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=2e-5)


@pytest.mark.parametrize("cin,k,stride,padding", [(3, 3, 2, "SAME"), (3, 7, 2, ((3, 3), (3, 3))), (5, 3, 1, "VALID"),
                                                  (8, 3, 2, "SAME")])
def test_pad_conv_equals_lax_conv(cin: int, k: int, stride: int, padding: object) -> None:
    """PadConv (input channels zero-padded to a multiple of 8): same params, outputs and gradients."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 13, 12, cin)), jnp.float32)
    conv = nn.Conv(5, (k, k), (stride, stride), padding=padding)
    pad = nets.PadConv(5, (k, k), (stride, stride), padding=padding)
    p, want = _same_params_and_outputs(conv, pad, x, atol=1e-5)
    w = jnp.cos(want)
    g_want = jax.jit(jax.grad(lambda q: jnp.sum(conv.apply(q, x) * w)))(p)
    g_got = jax.jit(jax.grad(lambda q: jnp.sum(pad.apply(q, x) * w)))(p)
    for a, b in zip(jax.tree.leaves(g_want), jax.tree.leaves(g_got), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=2e-5)


def test_s2d_lowering_keeps_nn_conv_where_the_stride_is_not_2() -> None:
    assert isinstance(nets._conv("s2d", 4, (3, 3), (2, 2)), nets.S2DConv)
    assert type(nets._conv("s2d", 4, (3, 3), (1, 1))) is nn.Conv
    assert type(nets._conv("xla", 4, (3, 3), (2, 2))) is nn.Conv
    assert type(nets._conv("pad", 4, (3, 3), (1, 1))) is nets.PadConv


@pytest.mark.parametrize("encoder,size,strides", [("conv", 16, (2, 1)), ("conv", 15, (2, 1)), ("conv", 16, (1, 2)),
                                                  ("resnet10", 17, (2, 1))])
def test_conv_lowerings_are_the_same_encoder(encoder: str, size: int, strides: tuple[int, int]) -> None:
    """Every lowering: the same param tree, embedding and encoder gradients as lax.conv ("xla")."""
    import dataclasses

    r = np.random.default_rng(1)
    obs = {"wrist_1": r.integers(0, 256, (2, size, size, 3), dtype=np.uint8), "state": r.normal(size=(2, 19))}
    base = nets.NetworkConfig(image_keys=("wrist_1",), encoder=encoder, resnet_width=8, conv_features=(8, 8),
                              conv_strides=strides, bottleneck_dim=16, proprio_latent_dim=8, conv_lowering="xla")
    shapes = jax.eval_shape(lambda: nets.ObservationEncoder(base).init(jax.random.PRNGKey(0), obs))
    params = jax.tree.map(lambda s: (0.1 * r.normal(size=s.shape)).astype(s.dtype), shapes)  # no compiled init

    def grads(cfg: nets.NetworkConfig):  # jitted: op by op, the ResNet's gradients take seconds per lowering
        def f(p):
            emb = nets.encode(cfg, p, obs)
            return jnp.sum(emb * jnp.arange(24.0)), emb

        (_, emb), g = jax.jit(jax.value_and_grad(f, has_aux=True))(params)
        return emb, g

    want, g_want = grads(base)
    for low in nets.CONV_LOWERINGS:
        cfg = dataclasses.replace(base, conv_lowering=low)
        init = jax.eval_shape(nets.ObservationEncoder(cfg).init, jax.random.PRNGKey(0), obs)
        assert init == shapes  # same param names, shapes and dtypes
        got, g_got = (want, g_want) if cfg == base else grads(cfg)  # "xla" is the reference: computed above
        np.testing.assert_allclose(got, want, atol=2e-5)
        for a, b in zip(jax.tree.leaves(g_want), jax.tree.leaves(g_got), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * float(np.abs(a).max()) + 1e-6)


def test_patchify_stem_keeps_the_map_size_and_its_lowerings_agree() -> None:
    """conv_kernel_sizes (4, 3, 3, 3) with strides (4, 2, 2, 1): the default trunk's final map size from a
    4x4/4 patch stem (checked through the spatial-embedding kernel's shape); `stem_patches` lowers that
    stem to one matmul over 4x4 patches and gives the same embedding."""
    import dataclasses

    r = np.random.default_rng(2)
    obs = {"wrist_1": r.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8), "state": r.normal(size=(2, 19))}
    base = nets.NetworkConfig(image_keys=("wrist_1",), conv_features=(8, 8, 8, 8), bottleneck_dim=16,
                              proprio_latent_dim=8)
    patch = dataclasses.replace(base, conv_kernel_sizes=(4, 3, 3, 3), conv_strides=(4, 2, 2, 1))
    spatial = lambda cfg: jax.eval_shape(  # noqa: E731
        nets.ObservationEncoder(cfg).init, jax.random.PRNGKey(0), obs)["params"]["image_wrist_1"]["spatial"]
    assert spatial(patch)["kernel"].shape == spatial(base)["kernel"].shape == (2, 2, 8, 8)
    trunk = jax.eval_shape(nets.ObservationEncoder(patch).init, jax.random.PRNGKey(0), obs)
    assert trunk["params"]["image_wrist_1"]["trunk"]["conv0"]["kernel"].shape == (4, 4, 3, 8)
    params = jax.jit(nets.ObservationEncoder(patch).init)(jax.random.PRNGKey(0), obs)
    want = jax.jit(lambda p: nets.encode(patch, p, obs))(params)
    for low in ("stem_patches", "patches"):
        got = jax.jit(lambda p, low=low: nets.encode(dataclasses.replace(patch, conv_lowering=low), p, obs))(params)
        np.testing.assert_allclose(got, want, atol=2e-5)
