"""DrQ random-shift augmentation on the device: edge-pad by `pad` pixels and random-crop back.

Owns `random_shift` (one batch of images) and `augment_observations` (every camera of an observation
dict, each with its own key). Pure jnp, meant to run inside the jitted update. The crop is expressed
as two batched gathers with clipped indices, which is exactly edge padding followed by a crop, with no
padded copy and no per-sample loop. Works on uint8 (before the /255 in the encoder) and on floats.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp


def random_shift(images: jax.Array, rng: jax.Array, pad: int = 4) -> jax.Array:
    """Per-sample integer shift in [-pad, pad] on each axis, edge values replicated; shape/dtype kept.

    images: (B, H, W, C). Output[b, i, j] = images[b, clip(i + dy_b, 0, H-1), clip(j + dx_b, 0, W-1)].
    """
    if pad == 0:
        return images
    b, h, w, _ = images.shape
    shifts = jax.random.randint(rng, (2, b), -pad, pad + 1)
    rows = jnp.clip(jnp.arange(h)[None, :] + shifts[0][:, None], 0, h - 1)  # (B, H)
    cols = jnp.clip(jnp.arange(w)[None, :] + shifts[1][:, None], 0, w - 1)  # (B, W)
    out = jnp.take_along_axis(images, rows[:, :, None, None], axis=1, mode="clip")
    return jnp.take_along_axis(out, cols[:, None, :, None], axis=2, mode="clip")


def augment_observations(
    observations: Mapping[str, jax.Array], rng: jax.Array, image_keys: Sequence[str], pad: int = 4
) -> dict[str, jax.Array]:
    """Random-shift every camera in `image_keys` independently; other entries pass through."""
    out = dict(observations)
    for key, k in zip(image_keys, jax.random.split(rng, len(image_keys)), strict=True):
        out[key] = random_shift(observations[key], k, pad)
    return out
