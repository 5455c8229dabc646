"""DrQ random shift: shapes, dtypes, shift bounds, edge replication, per-sample independence."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx.agents.augment import augment_observations, random_shift

SHIFT = jax.jit(random_shift, static_argnums=2)


def _coord_images(b: int, h: int, w: int) -> np.ndarray:
    """Channel 0 = row index, channel 1 = column index, channel 2 = sample index (uint8)."""
    img = np.zeros((b, h, w, 3), np.uint8)
    img[..., 0] = np.arange(h)[None, :, None]
    img[..., 1] = np.arange(w)[None, None, :]
    img[..., 2] = np.arange(b)[:, None, None]
    return img


def test_shift_shape_dtype_bounds_and_edges() -> None:
    b, h, w, pad = 64, 32, 24, 4
    img = _coord_images(b, h, w)
    out = np.asarray(SHIFT(jnp.asarray(img), jax.random.PRNGKey(0), pad))
    assert out.shape == img.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[..., 2], img[..., 2])  # no mixing across samples
    rows, cols = out[..., 0].astype(int), out[..., 1].astype(int)
    # per sample: one integer shift per axis, |shift| <= pad, indices clipped (edge padding)
    dys, dxs = [], []
    for i in range(b):
        r, c = rows[i, :, 0], cols[i, 0, :]
        assert (rows[i] == r[:, None]).all() and (cols[i] == c[None, :]).all()
        dy = int(r[h // 2] - h // 2)
        dx = int(c[w // 2] - w // 2)
        assert abs(dy) <= pad and abs(dx) <= pad
        np.testing.assert_array_equal(r, np.clip(np.arange(h) + dy, 0, h - 1))
        np.testing.assert_array_equal(c, np.clip(np.arange(w) + dx, 0, w - 1))
        dys.append(dy)
        dxs.append(dx)
    assert len(set(dys)) >= 5 and len(set(dxs)) >= 5  # shifts vary per sample over [-4, 4]
    assert min(dys) == -pad and max(dys) == pad


def test_shift_float_range_and_pad_zero() -> None:
    x = jax.random.uniform(jax.random.PRNGKey(1), (8, 16, 16, 3), minval=-2.0, maxval=3.0)
    y = SHIFT(x, jax.random.PRNGKey(2), 4)
    assert y.dtype == x.dtype and float(y.min()) >= float(x.min()) and float(y.max()) <= float(x.max())
    assert random_shift(x, jax.random.PRNGKey(2), 0) is x


def test_augment_observations_independent_per_camera_and_passthrough() -> None:
    img = jnp.asarray(_coord_images(32, 16, 16))
    obs = {"wrist_1": img, "wrist_2": img, "state": jnp.ones((32, 19))}
    cams = ("wrist_1", "wrist_2")
    out = jax.jit(augment_observations, static_argnums=(2, 3))(obs, jax.random.PRNGKey(3), cams, 4)
    np.testing.assert_array_equal(out["state"], obs["state"])
    assert not np.array_equal(out["wrist_1"], out["wrist_2"])  # each camera draws its own shifts
    out2 = augment_observations(obs, jax.random.PRNGKey(4), cams, 4)
    assert not np.array_equal(out["wrist_1"], out2["wrist_1"])  # obs / next_obs use different keys
