"""Encoders: ResNet-10 variant forward, weights file save/load round trip, shape-mismatch refusal."""

from __future__ import annotations

from pathlib import Path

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
