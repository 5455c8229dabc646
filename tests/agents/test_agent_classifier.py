"""The reward classifier's network and training step (agents/classifier.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.agents import NetworkConfig
from symmgrid_mjx.agents import classifier as C

SIZE = 16


def tiny_config(**kw) -> C.ClassifierConfig:
    net = NetworkConfig(image_keys=("cam",), use_proprio=False, conv_features=(8, 8), hidden_dims=(16,),
                        bottleneck_dim=8, num_spatial_blocks=2)
    return C.ClassifierConfig(network=net, **kw)


def separable(n: int, seed: int) -> tuple[dict, np.ndarray]:
    """Noise images; positives carry a bright 6x6 square somewhere (a DrQ shift keeps it in view)."""
    rng = np.random.default_rng(seed)
    x = rng.integers(0, 100, (n, SIZE, SIZE, 3), dtype=np.uint8)
    y = (np.arange(n) % 2).astype(np.uint8)
    for i in np.flatnonzero(y):
        r, c = rng.integers(2, SIZE - 8, 2)
        x[i, r:r + 6, c:c + 6] = 255
    return {"cam": x}, y


def test_config_refuses_proprio_and_no_cameras():
    with pytest.raises(ValueError, match="use_proprio=True is invalid"):
        C.ClassifierConfig(network=NetworkConfig(image_keys=("cam",), use_proprio=True))
    with pytest.raises(ValueError, match="image_keys"):
        C.ClassifierConfig(network=NetworkConfig(image_keys=(), use_proprio=False))
    cfg = tiny_config()
    assert C.ClassifierConfig.from_dict(cfg.to_dict()) == cfg


def test_success_threshold_is_half_exactly():
    """Logits set through the output bias: sigmoid(0) = 0.5 counts as success, the next float below does not."""
    cfg = tiny_config()
    images = {"cam": jnp.zeros((3, SIZE, SIZE, 3), jnp.uint8)}
    params = C.init_classifier(cfg, images, jax.random.PRNGKey(0))
    base = C.logits(cfg, params, images)
    bias = params["params"]["logit"]["bias"]

    def with_logit(z):
        p = jax.tree.map(lambda a: a, params)
        p["params"]["logit"]["bias"] = bias - base[0] + z
        return p

    assert float(C.logits(cfg, with_logit(0.0), images)[0]) == 0.0  # p = 0.5 exactly
    assert float(C.success(cfg, with_logit(0.0), images)[0]) == 1.0
    assert float(C.success(cfg, with_logit(-1e-3), images)[0]) == 0.0  # p just below 0.5
    assert float(C.success(cfg, with_logit(1e-3), images)[0]) == 1.0


def test_balanced_indices_half_from_each_class():
    pos, neg = jnp.array([1, 3, 5]), jnp.array([0, 2, 4, 6, 8])
    idx = np.asarray(C.balanced_indices(jax.random.PRNGKey(1), pos, neg, 64))
    assert np.isin(idx[:32], pos).all() and np.isin(idx[32:], neg).all()
    assert set(idx[:32]) == {1, 3, 5}  # with replacement, every positive drawn at this size


def test_learns_a_separable_case():
    cfg = tiny_config(learning_rate=3e-3)
    images, labels = separable(64, 0)
    params = C.init_classifier(cfg, images, jax.random.PRNGKey(0))
    state = C.ClassifierTrainState.create(cfg, params)
    pos, neg = jnp.flatnonzero(labels == 1), jnp.flatnonzero(labels == 0)
    run = jax.jit(lambda st, k: C.train_steps(cfg, st, images, jnp.asarray(labels, jnp.float32), pos, neg, k, 150, 32))
    state, m = run(state, jax.random.PRNGKey(1))
    assert int(state.step) == 150
    test_x, test_y = separable(64, 1)
    acc = float(np.mean(np.asarray(C.success(cfg, state.params, test_x)) == test_y))
    assert acc >= 0.95, (acc, m)
