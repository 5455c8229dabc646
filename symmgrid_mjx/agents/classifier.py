"""The binary reward classifier SERL trains for image-rewarded tasks: p(success | images), r = 1[p >= 0.5].

Owns `ClassifierConfig` (the cameras and the encoder, the learner's own `NetworkConfig` fields: the compact
conv trunk or the ResNet-10 variant, one encoder per camera), the flax module (encoders -> MLP -> one logit),
and pure functions: `init_classifier`, `logits`, `success` (the 0.5 sigmoid threshold), and the training
step `train_steps` (balanced batches drawn on the device, DrQ random-shift augmentation, binary cross-entropy,
Adam), jitted by the caller. Images are uint8 (B, H, W, 3) per camera, as the env and the robot give them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from symmgrid_mjx.agents import augment
from symmgrid_mjx.agents import networks as nets

THRESHOLD = 0.5  # SERL's cable and bin rewards: sigmoid(logit) >= 0.5 (spec/SERL_INTERFACE.md, section 2)


@dataclasses.dataclass(frozen=True)
class ClassifierConfig:
    """The classifier's cameras and encoder (a `NetworkConfig` without proprio), and its optimiser."""

    network: nets.NetworkConfig = dataclasses.field(default_factory=lambda: nets.NetworkConfig(
        use_proprio=False, hidden_dims=(256,), bottleneck_dim=64))
    learning_rate: float = 3e-4
    augment_pad: int = 4  # DrQ random shift (pixels at 128^2; scaled with the image size)

    def __post_init__(self) -> None:
        if self.network.use_proprio:
            raise ValueError("network.use_proprio=True is invalid for the reward classifier; allowed: False "
                             "(it sees images only, as SERL's)")
        if not self.network.image_keys:
            raise ValueError("network.image_keys=() is invalid; allowed: one or more cameras")
        if not (isinstance(self.learning_rate, float) and self.learning_rate > 0):
            raise ValueError(f"learning_rate={self.learning_rate!r} is invalid; allowed: a float > 0")
        if not isinstance(self.augment_pad, int) or self.augment_pad < 0:
            raise ValueError(f"augment_pad={self.augment_pad!r} is invalid; allowed: an integer >= 0")

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.network.image_keys

    def to_dict(self) -> dict[str, Any]:
        return {"network": self.network.to_dict(), "learning_rate": self.learning_rate,
                "augment_pad": self.augment_pad}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ClassifierConfig:
        return cls(network=nets.NetworkConfig.from_dict(d["network"]), learning_rate=float(d["learning_rate"]),
                   augment_pad=int(d["augment_pad"]))


class BinaryClassifier(nn.Module):
    """One encoder per camera (the learner's `ObservationEncoder`), concatenated -> MLP -> one logit."""

    cfg: nets.NetworkConfig

    @nn.compact
    def __call__(self, images: Mapping[str, jax.Array]) -> jax.Array:
        x = nets.ObservationEncoder(self.cfg, name="encoder")(images)
        x = nets.MLP(self.cfg.hidden_dims, self.cfg.dtype, name="mlp")(x)
        return nn.Dense(1, name="logit")(x)[..., 0].astype(jnp.float32)


def init_classifier(cfg: ClassifierConfig, images: Mapping[str, jax.Array], rng: jax.Array) -> nets.Params:
    """Fresh params for images shaped like `images` (a batch)."""
    return BinaryClassifier(cfg.network).init(rng, {k: images[k] for k in cfg.cameras})


def logits(cfg: ClassifierConfig, params: nets.Params, images: Mapping[str, jax.Array]) -> jax.Array:
    """(B,) logits of a batch of images ({camera: (B, H, W, 3) uint8})."""
    return BinaryClassifier(cfg.network).apply(params, {k: images[k] for k in cfg.cameras})


def success(cfg: ClassifierConfig, params: nets.Params, images: Mapping[str, jax.Array]) -> jax.Array:
    """(B,) float32 in {0, 1}: sigmoid(logit) >= 0.5, the reward SERL's classifier wrapper gives."""
    return (jax.nn.sigmoid(logits(cfg, params, images)) >= THRESHOLD).astype(jnp.float32)


class ClassifierTrainState(struct.PyTreeNode):
    params: nets.Params
    opt_state: Any
    step: jax.Array
    tx: optax.GradientTransformation = struct.field(pytree_node=False)

    @classmethod
    def create(cls, cfg: ClassifierConfig, params: nets.Params) -> ClassifierTrainState:
        tx = optax.adam(cfg.learning_rate)
        return cls(params=params, opt_state=tx.init(params), step=jnp.zeros((), jnp.int32), tx=tx)


def loss_fn(cfg: ClassifierConfig, params: nets.Params, images: Mapping[str, jax.Array],
            labels: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Mean binary cross-entropy and the batch accuracy at the 0.5 threshold."""
    z = logits(cfg, params, images)
    loss = jnp.mean(optax.sigmoid_binary_cross_entropy(z, labels))
    acc = jnp.mean((jax.nn.sigmoid(z) >= THRESHOLD) == (labels > 0.5))
    return loss, {"loss": loss, "accuracy": acc}


def balanced_indices(rng: jax.Array, positives: jax.Array, negatives: jax.Array, batch_size: int) -> jax.Array:
    """`batch_size` dataset indices, half drawn uniformly (with replacement) from `positives`, half from
    `negatives` (index arrays into the dataset)."""
    kp, kn = jax.random.split(rng)
    half = batch_size // 2
    p = positives[jax.random.randint(kp, (half,), 0, positives.shape[0])]
    n = negatives[jax.random.randint(kn, (batch_size - half,), 0, negatives.shape[0])]
    return jnp.concatenate([p, n])


def train_steps(cfg: ClassifierConfig, state: ClassifierTrainState, images: Mapping[str, jax.Array],
                labels: jax.Array, positives: jax.Array, negatives: jax.Array, rng: jax.Array,
                num_steps: int, batch_size: int) -> tuple[ClassifierTrainState, dict[str, jax.Array]]:
    """`num_steps` Adam steps on balanced, augmented batches drawn from the device-resident dataset
    (`images` {camera: (N, H, W, 3)}, `labels` (N,), the train split's `positives`/`negatives` indices).
    Pure (a `lax.scan`); returns the metrics averaged over the steps."""
    images, labels = {c: jnp.asarray(images[c]) for c in cfg.cameras}, jnp.asarray(labels, jnp.float32)
    pad = max(1, round(cfg.augment_pad * images[cfg.cameras[0]].shape[1] / 128)) if cfg.augment_pad else 0

    def one(st: ClassifierTrainState, key: jax.Array):
        k_idx, k_aug = jax.random.split(key)
        idx = balanced_indices(k_idx, positives, negatives, batch_size)
        batch = augment.augment_observations({c: images[c][idx] for c in cfg.cameras}, k_aug, cfg.cameras, pad)
        (_, m), g = jax.value_and_grad(lambda p: loss_fn(cfg, p, batch, labels[idx]), has_aux=True)(st.params)
        updates, opt_state = st.tx.update(g, st.opt_state, st.params)
        return st.replace(params=optax.apply_updates(st.params, updates), opt_state=opt_state, step=st.step + 1), m

    state, metrics = jax.lax.scan(one, state, jax.random.split(rng, num_steps))
    return state, jax.tree.map(jnp.mean, metrics)
