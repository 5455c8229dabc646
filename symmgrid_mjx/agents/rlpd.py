"""RLPD as SERL configures it (DrQ encoders, 10-head critic ensemble, tanh-Gaussian actor).

Owns `AgentConfig` (frozen, validated), the immutable `RLPDAgent` pytree and its pure update functions:
  update(agent, batches)        U = n * critic_actor_ratio sub-batches on a leading axis: n rounds of
                                (ratio critic updates under lax.scan, then one actor + temperature
                                update on the round's last sub-batch, with the same augmentation).
  update_critic(agent, batch)   one critic update (+ soft target update); the naive building block.
  update_actor(agent, batch)    one actor + temperature update.
  sample_actions(agent, obs, rng, deterministic)  delegates to `symmgrid_mjx.policy.policy_apply`.
None of these are jitted here: the training loop jits (and donates) the step that calls them.
`AgentConfig.update_loop` picks lax.scan or a straight-line loop for the U updates ("auto": straight
line on XLA:CPU, where a conv weight gradient inside a while loop ran ~20x slower; scan elsewhere).

Design notes: the critic owns the encoder (its loss trains it); the actor sees the critic's embedding
through stop_gradient. One encoder pass on obs is shared by all heads; next_obs is encoded once (by the
target encoder by default, as SERL's target params include the encoder) and serves both the next-action
sample and the target heads; only the sampled subset of target heads is evaluated.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from symmgrid_mjx.agents import networks as nets
from symmgrid_mjx.agents.augment import augment_observations

Batch = Mapping[str, Any]
OPTIMIZER_LAYOUTS = ("tree", "flat")
ACTOR_EMBEDDINGS = ("fresh", "reuse")
TARGET_BATCHINGS = ("per_update", "per_call")
Info = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Static hyperparameters (SERL's RLPD defaults). Hashable: a non-pytree field of the agent."""

    action_dim: int = 6
    image_keys: tuple[str, ...] = ("wrist_1", "wrist_2")
    # networks
    encoder: str = "conv"
    conv_features: tuple[int, ...] = (32, 32, 32, 32)
    conv_strides: tuple[int, ...] = (2, 2, 2, 2)
    conv_kernel_sizes: tuple[int, ...] = (3,)  # see NetworkConfig
    resnet_width: int = 64
    freeze_trunk: bool = False
    num_spatial_blocks: int = 8
    bottleneck_dim: int = 256
    use_proprio: bool = True
    proprio_latent_dim: int = 64
    hidden_dims: tuple[int, ...] = (256, 256)
    std_min: float = 1e-5
    std_max: float = 5.0
    compute_dtype: str = "float32"
    camera_batching: str = "per_camera"  # see NetworkConfig
    conv_lowering: str = "xla"  # see NetworkConfig
    # RLPD
    num_critics: int = 10
    critic_subsample_size: int = 2
    discount: float = 0.96
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temp_lr: float = 3e-4
    init_temperature: float = 1e-2
    target_entropy: float | None = None  # None -> -action_dim / 2
    backup_entropy: bool = False
    critic_actor_ratio: int = 4
    next_obs_encoder: str = "target"  # "target" (SERL) | "online" (DrQ-v2: current encoder, no grad)
    augment_pad: int = 4  # DrQ random shift; 0 disables
    # How `update` loops over the U sub-batches: "scan" (lax.scan), "unroll" (straight-line Python loop,
    # no while loop; longer compile) or "auto" = unroll on XLA:CPU when there are convs (image_keys),
    # scan otherwise. On XLA:CPU a conv's weight gradient inside a while loop ran ~20x slower than outside
    # one (jax 0.10, measured); a state-only agent has no convs, so unrolling would only cost compile time.
    update_loop: str = "auto"
    # "tree": Adam per parameter leaf. "flat": Adam on one concatenated vector (optax.flatten): the same
    # arithmetic in a few large kernels instead of one set per leaf (the critic has ~40 leaves).
    optimizer_layout: str = "tree"
    # What the round's actor update reads: "fresh" re-encodes the observations with the critic encoder
    # after the round's last critic update; "reuse" takes the embedding that last critic update computed
    # (same batch, same augmentation; encoder params one step older): one encoder pass fewer per round.
    actor_embedding: str = "fresh"
    # When the critic targets are computed. "per_update": each critic update's own, from the target
    # critic and actor as they are then (SERL). "per_call": all U targets of an `update` call first, in one
    # pass over U * B next observations, from the call's initial target critic and actor: target params up
    # to U - 1 critic updates old (tau = 0.005: an EMA over ~200 updates) and the actor up to U / ratio - 1
    # actor updates old. An approximation, for throughput; not SERL's default.
    target_batching: str = "per_update"

    def __post_init__(self) -> None:
        for name in ("image_keys", "conv_features", "conv_strides", "conv_kernel_sizes", "hidden_dims"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

        def check(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                raise ValueError(f"AgentConfig.{name}={getattr(self, name)!r} invalid; allowed: {allowed}")

        check("action_dim", isinstance(self.action_dim, int) and self.action_dim >= 1, "int >= 1")
        check("image_keys", all(isinstance(k, str) and k and k != "state" for k in self.image_keys),
              "non-empty camera names other than 'state'")
        check("use_proprio", self.use_proprio or len(self.image_keys) > 0, "True when no image_keys")
        check("encoder", self.encoder in nets.ENCODERS, " | ".join(nets.ENCODERS))
        check("compute_dtype", self.compute_dtype in nets.COMPUTE_DTYPES, " | ".join(nets.COMPUTE_DTYPES))
        check("conv_lowering", self.conv_lowering in nets.CONV_LOWERINGS, " | ".join(nets.CONV_LOWERINGS))
        check("camera_batching", self.camera_batching in nets.CAMERA_BATCHING, " | ".join(nets.CAMERA_BATCHING))
        check("conv_features", len(self.conv_features) >= 1 and all(f >= 1 for f in self.conv_features),
              "one or more ints >= 1")
        check("conv_strides", len(self.conv_strides) == len(self.conv_features)
              and all(s >= 1 for s in self.conv_strides), "ints >= 1, as many as conv_features")
        check("conv_kernel_sizes", len(self.conv_kernel_sizes) in (1, len(self.conv_features))
              and all(isinstance(k, int) and k >= 1 for k in self.conv_kernel_sizes),
              "ints >= 1: one for every layer, or as many as conv_features")
        check("resnet_width", self.resnet_width >= 4 and self.resnet_width % 4 == 0,
              "multiple of 4 (GroupNorm with 4 groups)")
        check("num_spatial_blocks", self.num_spatial_blocks >= 1, "int >= 1")
        check("bottleneck_dim", self.bottleneck_dim >= 1, "int >= 1")
        check("proprio_latent_dim", self.proprio_latent_dim >= 1, "int >= 1")
        check("hidden_dims", len(self.hidden_dims) >= 1 and all(h >= 1 for h in self.hidden_dims),
              "one or more ints >= 1")
        check("std_min", 0 < self.std_min < self.std_max, "0 < std_min < std_max")
        check("num_critics", isinstance(self.num_critics, int) and self.num_critics >= 1, "int >= 1")
        check("critic_subsample_size", 1 <= self.critic_subsample_size <= self.num_critics,
              f"1..num_critics ({self.num_critics})")
        check("discount", 0.0 <= self.discount <= 1.0, "[0, 1]")
        check("tau", 0.0 < self.tau <= 1.0, "(0, 1]")
        for lr in ("actor_lr", "critic_lr", "temp_lr"):
            check(lr, self.__dict__[lr] > 0 and math.isfinite(self.__dict__[lr]), "finite > 0")
        check("init_temperature", self.init_temperature > 0, "> 0")
        check("target_entropy", self.target_entropy is None or math.isfinite(self.target_entropy),
              "None or a finite float")
        check("critic_actor_ratio", isinstance(self.critic_actor_ratio, int) and self.critic_actor_ratio >= 1,
              "int >= 1")
        check("next_obs_encoder", self.next_obs_encoder in ("target", "online"), "target | online")
        check("augment_pad", isinstance(self.augment_pad, int) and self.augment_pad >= 0, "int >= 0")
        check("update_loop", self.update_loop in ("auto", "scan", "unroll"), "auto | scan | unroll")
        check("optimizer_layout", self.optimizer_layout in OPTIMIZER_LAYOUTS, " | ".join(OPTIMIZER_LAYOUTS))
        check("actor_embedding", self.actor_embedding in ACTOR_EMBEDDINGS, " | ".join(ACTOR_EMBEDDINGS))
        check("target_batching", self.target_batching in TARGET_BATCHINGS, " | ".join(TARGET_BATCHINGS))

    @property
    def target_entropy_value(self) -> float:
        return -self.action_dim / 2 if self.target_entropy is None else float(self.target_entropy)

    @property
    def network(self) -> nets.NetworkConfig:
        names = {f.name for f in dataclasses.fields(nets.NetworkConfig)}
        return nets.NetworkConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AgentConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown AgentConfig fields {unknown}")
        return cls(**dict(d))


def _adam(lr: float, layout: str = "tree") -> optax.GradientTransformation:
    return optax.flatten(optax.adam(lr)) if layout == "flat" else optax.adam(lr)


def _inv_softplus(x: float) -> float:
    return math.log(math.expm1(x))


class RLPDAgent(struct.PyTreeNode):
    """Immutable agent state. `critic` / `target_critic` = {"encoder", "heads"}; `temp` = raw scalar
    (temperature = softplus(temp)); `rng` a legacy uint32[2] key; `step` counts critic updates."""

    critic: nets.Params
    target_critic: nets.Params
    actor: nets.Params
    temp: jax.Array
    critic_opt: optax.OptState
    actor_opt: optax.OptState
    temp_opt: optax.OptState
    rng: jax.Array
    step: jax.Array
    actor_step: jax.Array
    config: AgentConfig = struct.field(pytree_node=False)

    @classmethod
    def create(
        cls, config: AgentConfig, observations: Mapping[str, Any], rng: jax.Array | int = 0
    ) -> RLPDAgent:
        """Initialise from an example observation batch (leading batch axis; extra keys ignored)."""
        if isinstance(rng, int):
            rng = jax.random.PRNGKey(rng)
        obs = _select_obs(observations, config)
        for k in config.image_keys:
            if obs[k].ndim != 4:
                raise ValueError(f"observation {k!r} must be (B, H, W, C); got shape {tuple(obs[k].shape)}")
        return _create_jit(config, obs, rng)

    @property
    def temperature(self) -> jax.Array:
        return jax.nn.softplus(self.temp)

    def policy_params(self) -> nets.PolicyParams:
        return nets.PolicyParams(encoder=self.critic["encoder"], actor=self.actor, config=self.config.network)


# ----------------------------------------------------------------------------------------------


def _create(config: AgentConfig, obs: dict[str, jax.Array], rng: jax.Array) -> RLPDAgent:
    rng, k_init = jax.random.split(rng)
    p = nets.init_params(config.network, k_init, obs, config.num_critics)
    critic = {"encoder": p["encoder"], "heads": p["heads"]}
    temp = jnp.asarray(_inv_softplus(config.init_temperature), jnp.float32)
    return RLPDAgent(
        critic=critic,
        target_critic=jax.tree.map(jnp.copy, critic),
        actor=p["actor"],
        temp=temp,
        critic_opt=_adam(config.critic_lr, config.optimizer_layout).init(critic),
        actor_opt=_adam(config.actor_lr, config.optimizer_layout).init(p["actor"]),
        temp_opt=_adam(config.temp_lr).init(temp),
        rng=rng,
        step=jnp.zeros((), jnp.int32),
        actor_step=jnp.zeros((), jnp.int32),
        config=config,
    )


_create_jit = jax.jit(_create, static_argnums=0)  # one compile instead of many eager ops


def _select_obs(observations: Mapping[str, Any], config: AgentConfig) -> dict[str, jax.Array]:
    keys = list(config.image_keys) + (["state"] if config.use_proprio else [])
    missing = [k for k in keys if k not in observations]
    if missing:
        raise ValueError(f"observations lack keys {missing}; have {sorted(observations)}")
    return {k: jnp.asarray(observations[k]) for k in keys}


def _aug_keys(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Per-update keys: obs augmentation, next_obs augmentation, next-action sample, head subset."""
    k = jax.random.split(key, 4)
    return k[0], k[1], k[2], k[3]


def _augment(obs: Mapping[str, jax.Array], key: jax.Array, config: AgentConfig) -> dict[str, jax.Array]:
    if config.augment_pad == 0 or not config.image_keys:
        return dict(obs)
    return augment_observations(obs, key, config.image_keys, config.augment_pad)


def critic_target(
    agent: RLPDAgent, next_obs: Mapping[str, jax.Array], rewards: jax.Array, masks: jax.Array,
    key_action: jax.Array, key_subset: jax.Array,
) -> tuple[jax.Array, Info]:
    """r + discount * mask * min over a random subset of target heads at (s', a' ~ pi(s')). No grad."""
    cfg, net = agent.config, agent.config.network
    src = agent.target_critic if cfg.next_obs_encoder == "target" else agent.critic
    next_emb = nets.encode(net, src["encoder"], next_obs)
    mean, std = nets.actor_dist(net, agent.actor, next_emb)
    next_a, next_logp = nets.sample_tanh_gaussian(mean, std, key_action)
    idx = jax.random.choice(key_subset, cfg.num_critics, (cfg.critic_subsample_size,), replace=False)
    sub = jax.tree.map(lambda p: p[idx], agent.target_critic["heads"])
    next_q = nets.critic_heads(net, sub, next_emb, next_a).min(axis=0)
    target = rewards + cfg.discount * masks * next_q
    if cfg.backup_entropy:
        target = target - cfg.discount * masks * agent.temperature * next_logp
    return jax.lax.stop_gradient(target), {"target_q": target.mean(), "next_q_subset": idx}


def _critic_step(
    agent: RLPDAgent, batch: Batch, key: jax.Array, target: jax.Array | None = None
) -> tuple[RLPDAgent, Info]:
    agent, info, _ = _critic_step_emb(agent, batch, key, target)
    return agent, info


def _batch_target(agent: RLPDAgent, batch: Batch, key: jax.Array) -> tuple[jax.Array, Info]:
    """The critic target of one sub-batch under the critic-update key `key` (its next_obs augmentation,
    next-action sample and head subset)."""
    cfg = agent.config
    _, k_next, k_act, k_sub = _aug_keys(key)
    next_obs = _augment(_select_obs(batch["next_observations"], cfg), k_next, cfg)
    rewards = jnp.asarray(batch["rewards"], jnp.float32)
    masks = jnp.asarray(batch["masks"], jnp.float32)
    return critic_target(agent, next_obs, rewards, masks, k_act, k_sub)


def _critic_step_emb(
    agent: RLPDAgent, batch: Batch, key: jax.Array, target: jax.Array | None = None
) -> tuple[RLPDAgent, Info, jax.Array]:
    """One critic update (toward `target` if given, else its own); also returns the (pre-update, no-grad)
    embedding of the augmented obs."""
    cfg, net = agent.config, agent.config.network
    obs = _augment(_select_obs(batch["observations"], cfg), _aug_keys(key)[0], cfg)
    actions = jnp.asarray(batch["actions"], jnp.float32)
    if target is None:
        target, tinfo = _batch_target(agent, batch, key)
    else:
        tinfo = {"target_q": target.mean()}

    def loss_fn(critic: nets.Params) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        emb = nets.encode(net, critic["encoder"], obs)  # one pass shared by all heads
        qs = nets.critic_heads(net, critic["heads"], emb, actions)  # (E, B)
        return jnp.mean((qs - target[None]) ** 2), (qs, emb)

    (loss, (qs, emb)), grads = jax.value_and_grad(loss_fn, has_aux=True)(agent.critic)
    updates, opt = _adam(cfg.critic_lr, cfg.optimizer_layout).update(grads, agent.critic_opt, agent.critic)
    critic = optax.apply_updates(agent.critic, updates)
    target_critic = optax.incremental_update(critic, agent.target_critic, cfg.tau)
    info = {"critic_loss": loss, "q": qs.mean(), "target_q": tinfo["target_q"],
            "critic_grad_norm": optax.tree.norm(grads)}
    agent = agent.replace(critic=critic, target_critic=target_critic, critic_opt=opt, step=agent.step + 1)
    return agent, info, jax.lax.stop_gradient(emb)


def _actor_step(
    agent: RLPDAgent, batch: Batch, key_obs: jax.Array, key_act: jax.Array, emb: jax.Array | None = None
) -> tuple[RLPDAgent, Info]:
    """Actor + temperature update; `emb` (given) replaces the encoder pass over the batch's obs."""
    cfg, net = agent.config, agent.config.network
    if emb is None:
        obs = _augment(_select_obs(batch["observations"], cfg), key_obs, cfg)
        emb = jax.lax.stop_gradient(nets.encode(net, agent.critic["encoder"], obs))  # actor: no encoder grad
    temperature = agent.temperature

    def actor_loss(actor: nets.Params) -> tuple[jax.Array, jax.Array]:
        mean, std = nets.actor_dist(net, actor, emb)
        a, logp = nets.sample_tanh_gaussian(mean, std, key_act)
        q = nets.critic_heads(net, agent.critic["heads"], emb, a).mean(axis=0)  # mean over the ensemble
        return jnp.mean(temperature * logp - q), logp

    (a_loss, logp), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(agent.actor)
    a_updates, a_opt = _adam(cfg.actor_lr, cfg.optimizer_layout).update(a_grads, agent.actor_opt, agent.actor)
    entropy = -jax.lax.stop_gradient(logp).mean()

    def temp_loss(raw: jax.Array) -> jax.Array:  # SERL's GEQ Lagrange multiplier on the entropy
        return jax.nn.softplus(raw) * (entropy - cfg.target_entropy_value)

    t_loss, t_grad = jax.value_and_grad(temp_loss)(agent.temp)
    t_updates, t_opt = _adam(cfg.temp_lr).update(t_grad, agent.temp_opt, agent.temp)
    agent = agent.replace(
        actor=optax.apply_updates(agent.actor, a_updates), actor_opt=a_opt,
        temp=optax.apply_updates(agent.temp, t_updates), temp_opt=t_opt, actor_step=agent.actor_step + 1,
    )
    info = {"actor_loss": a_loss, "entropy": entropy, "temperature": jax.nn.softplus(agent.temp),
            "temp_loss": t_loss}
    return agent, info


def update_critic(agent: RLPDAgent, batch: Batch) -> tuple[RLPDAgent, Info]:
    """One critic update on one batch (no leading U axis); consumes the agent's RNG."""
    rng, key = jax.random.split(agent.rng)
    return _critic_step(agent.replace(rng=rng), batch, key)


def update_actor(agent: RLPDAgent, batch: Batch) -> tuple[RLPDAgent, Info]:
    """One actor + temperature update on one batch; consumes the agent's RNG."""
    rng, k_obs, k_act = jax.random.split(agent.rng, 3)
    return _actor_step(agent.replace(rng=rng), batch, k_obs, k_act)


def _strip(batch: Batch) -> dict[str, Any]:
    """Keep the keys the learner reads (extra keys such as `copy_index` are ignored)."""
    return {k: batch[k] for k in ("observations", "actions", "rewards", "masks", "next_observations")}


def update(agent: RLPDAgent, batches: Batch) -> tuple[RLPDAgent, Info]:
    """U = n * critic_actor_ratio critic updates (lax.scan) and n actor + temperature updates.

    Each round of `critic_actor_ratio` sub-batches: critic updates on every sub-batch, then the actor and
    temperature on the round's last sub-batch with the same obs augmentation the critic saw. Returns the
    new agent and info (critic metrics averaged over all U updates, actor metrics over the n rounds).
    """
    cfg = agent.config
    batches = _strip(batches)
    u = jax.tree.leaves(batches["rewards"])[0].shape[0]
    ratio = cfg.critic_actor_ratio
    if u % ratio:
        raise ValueError(f"leading batch axis U={u} must be a multiple of critic_actor_ratio={ratio}")
    n = u // ratio
    rng, key = jax.random.split(agent.rng)
    keys = jax.random.split(key, (n, ratio + 1))  # ratio critic keys + one actor-sample key per round
    agent = agent.replace(rng=rng)
    targets = None
    if cfg.target_batching == "per_call":  # every sub-batch's target from the initial agent, one pass
        flat_keys = keys[:, :ratio].reshape((u,) + keys.shape[2:])
        targets = jax.vmap(lambda b, k: _batch_target(agent, b, k)[0])(batches, flat_keys)  # (U, B)
        targets = targets.reshape((n, ratio) + targets.shape[1:])
    rounds = jax.tree.map(lambda x: jnp.reshape(x, (n, ratio) + x.shape[1:]), batches)

    unroll = cfg.update_loop == "unroll" or (cfg.update_loop == "auto" and cpu_unrolls(cfg))

    def loop(body: Callable[[Any, Any], tuple[Any, Any]], carry: Any, xs: Any, n_: int) -> tuple[Any, Any]:
        """lax.scan, or its straight-line twin."""
        if not unroll:
            return jax.lax.scan(body, carry, xs)
        outs = []
        for i in range(n_):
            carry, out = body(carry, jax.tree.map(lambda v, i=i: v[i], xs))
            outs.append(out)
        return carry, jax.tree.map(lambda *v: jnp.stack(v), *outs)

    def critic_body(a: RLPDAgent, x: tuple[Batch, jax.Array, jax.Array | None]) -> tuple[RLPDAgent, Info]:
        return _critic_step(a, x[0], x[1], x[2])

    reuse = cfg.actor_embedding == "reuse"

    def round_body(a: RLPDAgent, x: tuple[Batch, jax.Array, Any]) -> tuple[RLPDAgent, tuple[Info, Info]]:
        rb, rk, rt = x
        last = jax.tree.map(lambda v: v[-1], rb)
        last_t = None if rt is None else rt[-1]
        if not reuse:
            a, c_info = loop(critic_body, a, (rb, rk[:ratio], rt), ratio)
            a, a_info = _actor_step(a, last, _aug_keys(rk[ratio - 1])[0], rk[ratio])
            return a, (c_info, a_info)
        # the first ratio - 1 critic updates, then the last one, which also hands the actor its embedding
        c_first = None
        if ratio > 1:
            first = jax.tree.map(lambda v: v[:ratio - 1], (rb, rt))
            a, c_first = loop(critic_body, a, (first[0], rk[:ratio - 1], first[1]), ratio - 1)
        a, c_last, emb = _critic_step_emb(a, last, rk[ratio - 1], last_t)
        c_info = jax.tree.map(lambda v: v[None], c_last)
        if c_first is not None:
            c_info = jax.tree.map(lambda f, v: jnp.concatenate([f, v]), c_first, c_info)
        a, a_info = _actor_step(a, last, _aug_keys(rk[ratio - 1])[0], rk[ratio], emb=emb)
        return a, (c_info, a_info)

    agent, (c_info, a_info) = loop(round_body, agent, (rounds, keys, targets), n)
    info = {k: jnp.mean(v) for k, v in {**c_info, **a_info}.items()}
    return agent, info


def cpu_unrolls(config: AgentConfig) -> bool:
    """Whether "auto" loops are written out straight-line: on XLA:CPU, for an agent with convs (image keys)."""
    return bool(config.image_keys) and jax.default_backend() == "cpu"


def sample_actions(
    agent: RLPDAgent, observations: Mapping[str, Any], rng: jax.Array | None = None,
    deterministic: bool = False,
) -> jax.Array:
    """Actions for batched (or single) observations: the same function evaluation and deploy use."""
    from symmgrid_mjx.policy import policy_apply  # policy.py imports this module; avoid the cycle

    return policy_apply(agent, observations, rng=rng, deterministic=deterministic)
