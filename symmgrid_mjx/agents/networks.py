"""Networks of the RLPD learner: per-camera pixel encoders, the proprio branch, the ensemble critic
heads and the tanh-Gaussian actor, plus a save/load pair for encoder weights.

Owns `NetworkConfig` (static, hashable) and the flax.linen module definitions, and small functional
wrappers around them (`encode`, `critic_heads`, `actor_dist`, `sample_tanh_gaussian`). Nothing here is
jitted by itself; `rlpd.py` and `policy.py` jit the functions that call these.

Parameter layout (plain nested dicts, what checkpoints store):
  encoder: {"params": {"image_<key>": {"trunk": ..., "spatial": ..., "bottleneck": ..., "norm": ...},
                       "proprio": ..., "proprio_norm": ...}}
  critic heads: the params of one `CriticHead` with a leading ensemble axis E on every leaf (vmapped).
  actor: {"params": ...} of one `ActorHead`.
Images arrive as uint8 and are scaled to [0, 1] inside the encoder.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

Params = Any  # a nested dict of arrays

ENCODERS = ("conv", "resnet10")
CONV_LOWERINGS = ("xla", "patches")
COMPUTE_DTYPES = ("float32", "bfloat16")
# Named compact conv trunks: (kernel sizes, strides) per layer; a 1-tuple applies to every layer.
# "patch4": a 4x4/4 patchify stem, then 3x3 convs with strides 2, 2, 1: the default's final map size (8x8 at
# 128^2) from a stem output a quarter the size.
CONV_TRUNKS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "default": ((3,), (2,)),
    "patch4": ((4, 3, 3, 3), (4, 2, 2, 1)),
}
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _check(ok: bool, name: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")


def _pos_ints(v: tuple[int, ...]) -> bool:
    return len(v) >= 1 and all(isinstance(x, int) and x >= 1 for x in v)


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Static description of the policy/critic networks (frozen, validated, hashable: a jit static argument).

    `image_keys` and `action_dim` come from the task (the trainer fills them)."""

    image_keys: tuple[str, ...] = ("wrist_1", "wrist_2")
    action_dim: int = 6
    encoder: str = "conv"  # "conv" (compact, trained from scratch) | "resnet10"
    conv_trunk: str = "default"  # a name in CONV_TRUNKS: the compact trunk's kernel sizes and strides
    conv_features: tuple[int, ...] = (32, 32, 32, 32)
    resnet_width: int = 64
    freeze_trunk: bool = False  # stop gradients below the spatial embeddings (SERL freezes its ResNet)
    num_spatial_blocks: int = 8
    bottleneck_dim: int = 256
    use_proprio: bool = True
    proprio_latent_dim: int = 64
    hidden_dims: tuple[int, ...] = (256, 256)
    std_min: float = 1e-5
    std_max: float = 5.0
    compute_dtype: str = "float32"  # convs and matmuls; params and LayerNorms stay fp32
    # Set by the trainer (`training.programs.conv_lowering`); not a user option (same function, same params).
    # "xla": lax.conv. "patches": the compact trunk's convs (the ResNet's 7x7 stem) as patch extraction + one
    # matmul (PatchConv): vmapped over seeds, batched GEMMs instead of grouped convs; on XLA:CPU, matmuls that
    # run as fast inside a scanned loop as outside one (a lax.conv weight gradient runs ~20x slower there).
    conv_lowering: str = "xla"

    def __post_init__(self) -> None:
        for name in ("image_keys", "conv_features", "hidden_dims"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

        def check(name: str, ok: bool, allowed: str) -> None:
            _check(ok, name, getattr(self, name), allowed)

        check("image_keys", all(isinstance(k, str) and k and k != "state" for k in self.image_keys),
              "non-empty camera names other than 'state'")
        check("action_dim", isinstance(self.action_dim, int) and self.action_dim >= 1, "int >= 1")
        check("use_proprio", self.use_proprio or len(self.image_keys) > 0, "True when there are no image_keys")
        check("encoder", self.encoder in ENCODERS, ", ".join(ENCODERS))
        check("conv_trunk", self.conv_trunk in CONV_TRUNKS, ", ".join(CONV_TRUNKS))
        check("conv_features", _pos_ints(self.conv_features), "one or more ints >= 1")
        n = {len(v) for v in CONV_TRUNKS[self.conv_trunk]} - {1}
        check("conv_features", not n or len(self.conv_features) in n,
              f"{next(iter(n), 1)} layers for conv_trunk={self.conv_trunk!r}")
        check("resnet_width", isinstance(self.resnet_width, int) and self.resnet_width >= 4
              and self.resnet_width % 4 == 0, "multiple of 4 (GroupNorm with 4 groups)")
        for name in ("num_spatial_blocks", "bottleneck_dim", "proprio_latent_dim"):
            check(name, isinstance(getattr(self, name), int) and getattr(self, name) >= 1, "int >= 1")
        check("hidden_dims", _pos_ints(self.hidden_dims), "one or more ints >= 1")
        check("std_min", 0 < self.std_min < self.std_max, "0 < std_min < std_max")
        check("compute_dtype", self.compute_dtype in COMPUTE_DTYPES, ", ".join(COMPUTE_DTYPES))
        check("conv_lowering", self.conv_lowering in CONV_LOWERINGS, ", ".join(CONV_LOWERINGS))

    @property
    def dtype(self) -> jnp.dtype:
        return jnp.bfloat16 if self.compute_dtype == "bfloat16" else jnp.float32

    @property
    def conv_layers(self) -> tuple[tuple[int, int, int], ...]:
        """(features, kernel size, stride) of every layer of the compact trunk."""
        n = len(self.conv_features)
        kernels, strides = (v * n if len(v) == 1 else v for v in CONV_TRUNKS[self.conv_trunk])
        return tuple(zip(self.conv_features, kernels, strides, strict=True))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: tuples as lists."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NetworkConfig:
        """Inverse of `to_dict`; unknown keys are refused."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        _check(not unknown, "NetworkConfig keys", unknown, ", ".join(names))
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# ----------------------------------------------------------------------------------------------
# Modules.


def _mlp_init() -> Any:
    return nn.initializers.xavier_uniform()  # SERL's default_init


class SpatialLearnedEmbeddings(nn.Module):
    """SERL's pooling: per channel, `num_features` learned spatial weightings summed over H, W."""

    num_features: int = 8
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (h, w, c, self.num_features))
        out = jnp.einsum("bhwc,hwcf->bcf", x.astype(self.dtype), kernel.astype(self.dtype))
        return out.reshape(b, c * self.num_features)


def _same_pads(size: int, k: int, s: int) -> tuple[int, int]:
    """lax's SAME padding for one spatial axis: output ceil(size / s), the extra pixel at the end."""
    total = max((-(-size // s) - 1) * s + k - size, 0)
    return total // 2, total - total // 2


class PatchConv(nn.Module):
    """nn.Conv (same param names, shapes and init) lowered as patch extraction + one matmul.

    The k*k shifted, strided slices of the zero-padded input are concatenated on the channel axis in
    (row, col, channel) order, i.e. the HWIO kernel flattened; then one (..., k*k*Cin) x (k*k*Cin, Cout)
    matmul. For a 3-channel stem this replaces a poorly vectorised conv by a dense GEMM. Where the patches
    tile the input exactly (kernel = stride, no padding: a patchify stem), the patches are one reshape.
    """

    features: int
    kernel_size: tuple[int, int]
    strides: tuple[int, int] = (1, 1)
    padding: Any = "SAME"  # "SAME" | ((lo, hi), (lo, hi))
    use_bias: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        (kh, kw), (sh, sw) = self.kernel_size, self.strides
        _, h, w, cin = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (kh, kw, cin, self.features))
        if self.padding == "SAME":
            ph, pw = _same_pads(h, kh, sh), _same_pads(w, kw, sw)
        else:
            ph, pw = (tuple(p) for p in self.padding)
        oh, ow = (h + sum(ph) - kh) // sh + 1, (w + sum(pw) - kw) // sw + 1
        x = x.astype(self.dtype)
        if (kh, kw) == (sh, sw) and sum(ph) == sum(pw) == 0 and (h, w) == (oh * sh, ow * sw):
            # Patches tile the input exactly (a patchify stem): one reshape + transpose, no slices.
            b = x.shape[0]
            cols = x.reshape(b, oh, kh, ow, kw, cin).transpose(0, 1, 3, 2, 4, 5).reshape(b, oh, ow, kh * kw * cin)
        else:
            x = jnp.pad(x, ((0, 0), ph, pw, (0, 0)))
            cols = jnp.concatenate([x[:, i:i + (oh - 1) * sh + 1:sh, j:j + (ow - 1) * sw + 1:sw, :]
                                    for i in range(kh) for j in range(kw)], axis=-1)
        y = cols @ kernel.reshape(kh * kw * cin, self.features).astype(self.dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros_init(), (self.features,)).astype(self.dtype)
        return y


def _conv(patches: bool, features: int, kernel_size: tuple[int, int], strides: tuple[int, int],
          **kw: Any) -> nn.Module:
    """One conv layer: PatchConv if `patches`, else nn.Conv (same params, same function)."""
    return (PatchConv if patches else nn.Conv)(features, kernel_size, strides, **kw)


class ConvTrunk(nn.Module):
    """Compact from-scratch encoder: convs with ReLU; `layers` = (features, kernel size, stride) each."""

    layers: tuple[tuple[int, int, int], ...]
    dtype: Any = jnp.float32
    lowering: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, (f, k, s) in enumerate(self.layers):
            x = _conv(self.lowering == "patches", f, (k, k), (s, s), padding="SAME", dtype=self.dtype,
                      name=f"conv{i}")(x)
            x = nn.relu(x)
        return x


class ResNetBlock(nn.Module):
    features: int
    strides: int = 1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        conv = lambda f, k, s, name: nn.Conv(  # noqa: E731
            f, (k, k), (s, s), padding="SAME", use_bias=False, dtype=self.dtype, name=name
        )
        norm = lambda name: nn.GroupNorm(num_groups=4, epsilon=1e-5, dtype=self.dtype, name=name)  # noqa: E731
        y = nn.relu(norm("norm1")(conv(self.features, 3, self.strides, "conv1")(x)))
        y = norm("norm2")(conv(self.features, 3, 1, "conv2")(y))
        if x.shape != y.shape:
            x = norm("proj_norm")(conv(self.features, 1, self.strides, "proj")(x))
        return nn.relu(x + y)


class ResNet10Trunk(nn.Module):
    """ResNet-10 (one basic block per stage, GroupNorm as in SERL), ImageNet-normalised input."""

    width: int = 64
    dtype: Any = jnp.float32
    lowering: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = (x - jnp.asarray(_IMAGENET_MEAN, x.dtype)) / jnp.asarray(_IMAGENET_STD, x.dtype)
        x = _conv(self.lowering == "patches", self.width, (7, 7), (2, 2), padding=((3, 3), (3, 3)),  # the stem only
                  use_bias=False, dtype=self.dtype, name="conv_init")(x)
        x = nn.relu(nn.GroupNorm(num_groups=4, epsilon=1e-5, dtype=self.dtype, name="norm_init")(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding="SAME")
        for i in range(4):
            x = ResNetBlock(self.width * 2**i, 1 if i == 0 else 2, self.dtype, name=f"block{i}")(x)
        return x


class PixelEncoder(nn.Module):
    """One camera: uint8 (B, H, W, 3) -> trunk -> spatial embeddings -> Dense -> LayerNorm -> tanh."""

    cfg: NetworkConfig

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        cfg, dt = self.cfg, self.cfg.dtype
        x = images.astype(dt) / jnp.asarray(255.0, dt)
        if cfg.encoder == "conv":
            x = ConvTrunk(cfg.conv_layers, dt, cfg.conv_lowering, name="trunk")(x)
        else:
            x = ResNet10Trunk(cfg.resnet_width, dt, cfg.conv_lowering, name="trunk")(x)
        if cfg.freeze_trunk:
            x = jax.lax.stop_gradient(x)
        x = SpatialLearnedEmbeddings(cfg.num_spatial_blocks, dt, name="spatial")(x)
        x = nn.Dense(cfg.bottleneck_dim, dtype=dt, name="bottleneck")(x)
        x = nn.LayerNorm(name="norm")(x.astype(jnp.float32))
        return jnp.tanh(x)


class ObservationEncoder(nn.Module):
    """All cameras (one encoder each) plus the proprio branch, concatenated."""

    cfg: NetworkConfig

    @nn.compact
    def __call__(self, observations: Mapping[str, jax.Array]) -> jax.Array:
        cfg = self.cfg
        feats = [PixelEncoder(cfg, name=f"image_{k}")(observations[k]) for k in cfg.image_keys]
        if cfg.use_proprio:
            s = nn.Dense(cfg.proprio_latent_dim, kernel_init=_mlp_init(), name="proprio")(
                observations["state"].astype(jnp.float32)
            )
            feats.append(jnp.tanh(nn.LayerNorm(name="proprio_norm")(s)))
        return jnp.concatenate(feats, axis=-1)


class MLP(nn.Module):
    """Dense -> LayerNorm -> tanh for every hidden layer (SERL's MLP with activate_final)."""

    hidden_dims: tuple[int, ...]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, h in enumerate(self.hidden_dims):
            x = nn.Dense(h, kernel_init=_mlp_init(), dtype=self.dtype, name=f"dense{i}")(x)
            x = jnp.tanh(nn.LayerNorm(name=f"norm{i}")(x.astype(jnp.float32)))
        return x


class CriticHead(nn.Module):
    """One Q head: [embedding, action] -> MLP -> scalar. Ensembled with jax.vmap over stacked params."""

    cfg: NetworkConfig

    @nn.compact
    def __call__(self, embedding: jax.Array, actions: jax.Array) -> jax.Array:
        x = jnp.concatenate([embedding, actions.astype(embedding.dtype)], axis=-1)
        x = MLP(self.cfg.hidden_dims, self.cfg.dtype, name="mlp")(x)
        return nn.Dense(1, kernel_init=_mlp_init(), name="out")(x)[..., 0]


class ActorHead(nn.Module):
    """Embedding -> MLP -> (mean, std) of the pre-tanh Gaussian (SERL's "exp" std, clipped)."""

    cfg: NetworkConfig

    @nn.compact
    def __call__(self, embedding: jax.Array) -> tuple[jax.Array, jax.Array]:
        cfg = self.cfg
        x = MLP(cfg.hidden_dims, cfg.dtype, name="mlp")(embedding)
        mean = nn.Dense(cfg.action_dim, kernel_init=_mlp_init(), name="mean")(x)
        log_std = nn.Dense(cfg.action_dim, kernel_init=_mlp_init(), name="log_std")(x)
        std = jnp.clip(jnp.exp(log_std), cfg.std_min, cfg.std_max)
        return mean, std


# ----------------------------------------------------------------------------------------------
# Functional wrappers.


class PolicyParams(struct.PyTreeNode):
    """Everything the deterministic/stochastic policy needs: encoder + actor params, static config."""

    encoder: Params
    actor: Params
    config: NetworkConfig = struct.field(pytree_node=False)


def encode(cfg: NetworkConfig, encoder_params: Params, observations: Mapping[str, jax.Array]) -> jax.Array:
    """Embedding (B, D): cameras in `cfg.image_keys` order, then the proprio latent (ObservationEncoder)."""
    return ObservationEncoder(cfg).apply(encoder_params, observations)


def critic_heads(
    cfg: NetworkConfig, head_params: Params, embedding: jax.Array, actions: jax.Array
) -> jax.Array:
    """Q values (E, B) of every head in `head_params` (leading axis E); one shared embedding."""
    return jax.vmap(CriticHead(cfg).apply, in_axes=(0, None, None))(head_params, embedding, actions)


def actor_dist(cfg: NetworkConfig, actor_params: Params, embedding: jax.Array) -> tuple[jax.Array, jax.Array]:
    return ActorHead(cfg).apply(actor_params, embedding)


def sample_tanh_gaussian(
    mean: jax.Array, std: jax.Array, rng: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """a = tanh(mean + std * eps) and its log-probability (tanh change of variables, stable form)."""
    u = mean + std * jax.random.normal(rng, mean.shape, mean.dtype)
    logp_u = -0.5 * ((u - mean) / std) ** 2 - jnp.log(std) - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))  # log(1 - tanh(u)^2)
    return jnp.tanh(u), jnp.sum(logp_u - log_det, axis=-1)


def init_params(
    cfg: NetworkConfig, rng: jax.Array, observations: Mapping[str, jax.Array], num_critics: int
) -> dict[str, Params]:
    """Fresh params: {"encoder", "heads" (stacked over num_critics), "actor"}."""
    k_enc, k_heads, k_actor = jax.random.split(rng, 3)
    enc = ObservationEncoder(cfg).init(k_enc, observations)
    emb = encode(cfg, enc, observations)
    actions = jnp.zeros(emb.shape[:1] + (cfg.action_dim,), jnp.float32)
    heads = jax.vmap(CriticHead(cfg).init, in_axes=(0, None, None))(
        jax.random.split(k_heads, num_critics), emb, actions
    )
    actor = ActorHead(cfg).init(k_actor, emb)
    return {"encoder": enc, "heads": heads, "actor": actor}


# ----------------------------------------------------------------------------------------------
# Encoder weights on disk (for the ResNet-10 variant; any flax params tree works).


def _flatten(tree: Mapping[str, Any], prefix: str = "", as_numpy: bool = True) -> dict[str, Any]:
    """{"a/b/c": leaf}; leaves as NumPy arrays, or as they are (`as_numpy=False`: traced arrays under jit)."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(_flatten(v, key, as_numpy))
        else:
            out[key] = np.asarray(v) if as_numpy else v
    return out


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, v in flat.items():
        node = out
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = np.asarray(v)
    return out


def save_params(path: str | os.PathLike, params: Mapping[str, Any]) -> None:
    """Save a params tree as .npz ("a/b/c" keys) or .msgpack (flax serialization), by extension."""
    path = os.fspath(path)
    tree = jax.tree.map(np.asarray, dict(params))
    if path.endswith(".npz"):
        with open(path, "wb") as f:
            np.savez(f, **_flatten(tree))
    elif path.endswith(".msgpack"):
        with open(path, "wb") as f:
            f.write(serialization.msgpack_serialize(tree))
    else:
        raise ValueError(f"weights file {path!r}: extension must be .npz or .msgpack")


def load_params(path: str | os.PathLike) -> dict[str, Any]:
    """Inverse of `save_params`; returns a nested dict of numpy arrays."""
    path = os.fspath(path)
    if path.endswith(".npz"):
        with np.load(path) as z:
            return _unflatten({k: z[k] for k in z.files})
    if path.endswith(".msgpack"):
        with open(path, "rb") as f:
            return serialization.msgpack_restore(f.read())
    raise ValueError(f"weights file {path!r}: extension must be .npz or .msgpack")


def replace_camera_encoders(encoder_params: Params, cameras: Mapping[str, Params]) -> Params:
    """`encoder_params` (an `ObservationEncoder`'s) with each camera's subtree `image_<camera>` replaced by
    `cameras`'s (pretrained weights, cast to the current dtypes); ValueError (one line) naming the first leaf
    whose name or shape differs. Works under jit (shapes are static)."""
    enc = {**encoder_params, "params": dict(encoder_params["params"])}
    for name, new in cameras.items():
        cur = enc["params"].get(name)
        if cur is None:
            raise ValueError(f"pretrained encoder {name!r} is invalid; allowed: the run's cameras "
                             f"{sorted(k for k in enc['params'] if k.startswith('image_'))}")
        cur_flat, new_flat = _flatten(cur, as_numpy=False), _flatten(new, as_numpy=False)
        for leaf in sorted(set(cur_flat) | set(new_flat)):
            a, b = cur_flat.get(leaf), new_flat.get(leaf)
            if a is None or b is None or jnp.shape(a) != jnp.shape(b):
                raise ValueError(f"pretrained encoder {name}/{leaf}: shape {None if b is None else jnp.shape(b)} "
                                 f"is invalid; allowed: {None if a is None else jnp.shape(a)} (the run's network)")
        enc["params"][name] = jax.tree.map(lambda a, b: jnp.asarray(b, a.dtype), cur, _unflatten(new_flat))
    return enc


def load_trunk_weights(
    encoder_params: Params, path: str | os.PathLike, image_keys: Sequence[str] | None = None
) -> Params:
    """Replace the trunk params of each camera's encoder with a trunk tree loaded from `path`.

    The file holds one trunk's params (e.g. a ResNet-10 `ResNet10Trunk` params dict, optionally under a
    top-level "params" key). Shapes must match (`replace_camera_encoders`): a mismatch raises ValueError
    naming the leaf.
    """
    loaded = load_params(path)
    loaded = loaded.get("params", loaded)
    keys = image_keys if image_keys is not None else [
        k[len("image_"):] for k in encoder_params["params"] if k.startswith("image_")
    ]
    cams = {f"image_{k}": {**encoder_params["params"][f"image_{k}"], "trunk": loaded} for k in keys}
    return replace_camera_encoders(encoder_params, cams)
