"""RLPD as SERL configures it (DrQ encoders, 10-head critic ensemble, tanh-Gaussian actor).

Owns `AgentConfig` (frozen, validated; the networks' part is its `network: NetworkConfig`), the immutable
`RLPDAgent` pytree and its pure functions:
  init_agent(config, observations, rng)  a fresh agent (`RLPDAgent.create` is its jitted host wrapper).
  update(agent, batches)         U = n * critic_actor_ratio sub-batches on a leading axis: n rounds of
                                 (critic_actor_ratio critic updates, then one actor + temperature update
                                 on the round's last sub-batch, with the same augmentation).
  update_critic / update_actor   one critic update (+ soft target update) / one actor + temperature update.
  critic_target, select_observations, scan_loop, cpu_unrolls.
Only `RLPDAgent.create` jits; the training loop jits (and donates) the step that calls the rest.

The critic owns the encoder (its loss trains it); the actor reads the critic's embedding under
stop_gradient. One encoder pass on obs serves all heads; next_obs is encoded once (by the target encoder by
default, as SERL's target params include the encoder) for both the next-action sample and the target heads,
and only the sampled subset of target heads is evaluated. Critic and actor use Adam on one flat vector
(optax.flatten: Adam's arithmetic in a few large kernels instead of one set per leaf).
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
Info = dict[str, jax.Array]
NEXT_OBS_ENCODERS = ("target", "online")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Static hyperparameters (SERL's RLPD defaults). Hashable: a non-pytree field of the agent."""

    network: nets.NetworkConfig = dataclasses.field(default_factory=nets.NetworkConfig)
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
    # Behaviour cloning in the actor loss: bc_weight x the squared error of the policy's mean action (tanh) to the
    # stored action, on the batch's demo rows (`batch["demo"]`). 0: SERL's RLPD (none).
    bc_weight: float = 0.0

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid; allowed: {allowed}")

        check("network", isinstance(self.network, nets.NetworkConfig), "a NetworkConfig")
        check("num_critics", isinstance(self.num_critics, int) and self.num_critics >= 1, "int >= 1")
        check("critic_subsample_size", isinstance(self.critic_subsample_size, int)
              and 1 <= self.critic_subsample_size <= self.num_critics, f"1..num_critics ({self.num_critics})")
        check("discount", 0.0 <= self.discount <= 1.0, "[0, 1]")
        check("tau", 0.0 < self.tau <= 1.0, "(0, 1]")
        for lr in ("actor_lr", "critic_lr", "temp_lr"):
            check(lr, getattr(self, lr) > 0 and math.isfinite(getattr(self, lr)), "finite > 0")
        check("init_temperature", self.init_temperature > 0, "> 0")
        check("target_entropy", self.target_entropy is None or math.isfinite(self.target_entropy),
              "None or a finite float")
        check("critic_actor_ratio", isinstance(self.critic_actor_ratio, int) and self.critic_actor_ratio >= 1,
              "int >= 1")
        check("next_obs_encoder", self.next_obs_encoder in NEXT_OBS_ENCODERS, ", ".join(NEXT_OBS_ENCODERS))
        check("augment_pad", isinstance(self.augment_pad, int) and self.augment_pad >= 0, "int >= 0")
        check("bc_weight", isinstance(self.bc_weight, int | float) and 0 <= self.bc_weight < math.inf,
              "a finite number >= 0")

    @property
    def target_entropy_value(self) -> float:
        return -self.network.action_dim / 2 if self.target_entropy is None else float(self.target_entropy)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: `network` as a nested dict, tuples as lists."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {**d, "network": self.network.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AgentConfig:
        """Inverse of `to_dict`; unknown keys are refused."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"AgentConfig keys={unknown!r} is invalid; allowed: {', '.join(names)}")
        d = dict(d)
        if "network" in d:
            d["network"] = nets.NetworkConfig.from_dict(d["network"])
        return cls(**d)


def _critic_opt(config: AgentConfig) -> optax.GradientTransformation:
    return optax.flatten(optax.adam(config.critic_lr))


def _actor_opt(config: AgentConfig) -> optax.GradientTransformation:
    return optax.flatten(optax.adam(config.actor_lr))


def _temp_opt(config: AgentConfig) -> optax.GradientTransformation:
    return optax.adam(config.temp_lr)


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
        """`init_agent` under jit (one compile instead of many eager ops); `rng` may be an int seed."""
        if isinstance(rng, int):
            rng = jax.random.PRNGKey(rng)
        return _init_agent_jit(config, select_observations(observations, config), rng)

    @property
    def temperature(self) -> jax.Array:
        return jax.nn.softplus(self.temp)

    def policy_params(self) -> nets.PolicyParams:
        return nets.PolicyParams(encoder=self.critic["encoder"], actor=self.actor, config=self.config.network)


# ----------------------------------------------------------------------------------------------


def select_observations(observations: Mapping[str, Any], config: AgentConfig) -> dict[str, jax.Array]:
    """The entries the networks read (the cameras, then "state" if use_proprio); other keys are dropped."""
    net = config.network
    keys = list(net.image_keys) + (["state"] if net.use_proprio else [])
    missing = [k for k in keys if k not in observations]
    if missing:
        raise ValueError(f"observations lack keys {missing}; have {sorted(observations)}")
    return {k: jnp.asarray(observations[k]) for k in keys}


def init_agent(config: AgentConfig, observations: Mapping[str, Any], rng: jax.Array,
               cameras: Mapping[str, nets.Params] | None = None) -> RLPDAgent:
    """A fresh agent from an example observation batch (leading batch axis; extra keys ignored). Pure and
    jittable (config static); vmap it over keys for several seeds. `cameras`: pretrained camera encoders
    ({"image_<camera>": params}, `networks.replace_camera_encoders`) in place of the random ones."""
    obs = select_observations(observations, config)
    for k in config.network.image_keys:
        if obs[k].ndim != 4:
            raise ValueError(f"observation {k!r} must be (B, H, W, C); got shape {tuple(obs[k].shape)}")
    rng, k_init = jax.random.split(rng)
    p = nets.init_params(config.network, k_init, obs, config.num_critics)
    encoder = p["encoder"] if cameras is None else nets.replace_camera_encoders(p["encoder"], cameras)
    critic = {"encoder": encoder, "heads": p["heads"]}
    temp = jnp.asarray(_inv_softplus(config.init_temperature), jnp.float32)
    return RLPDAgent(
        critic=critic,
        target_critic=jax.tree.map(jnp.copy, critic),
        actor=p["actor"],
        temp=temp,
        critic_opt=_critic_opt(config).init(critic),
        actor_opt=_actor_opt(config).init(p["actor"]),
        temp_opt=_temp_opt(config).init(temp),
        rng=rng,
        step=jnp.zeros((), jnp.int32),
        actor_step=jnp.zeros((), jnp.int32),
        config=config,
    )


_init_agent_jit = jax.jit(init_agent, static_argnums=0)


def _aug_keys(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Per-update keys: obs augmentation, next_obs augmentation, next-action sample, head subset."""
    k = jax.random.split(key, 4)
    return k[0], k[1], k[2], k[3]


def _augment(obs: Mapping[str, jax.Array], key: jax.Array, config: AgentConfig) -> dict[str, jax.Array]:
    keys = config.network.image_keys
    if config.augment_pad == 0 or not keys:
        return dict(obs)
    return augment_observations(obs, key, keys, config.augment_pad)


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


def _critic_step(agent: RLPDAgent, batch: Batch, key: jax.Array) -> tuple[RLPDAgent, Info]:
    """One critic update toward its own target; `key` gives the obs and next_obs augmentations, the
    next-action sample and the target-head subset."""
    cfg, net = agent.config, agent.config.network
    k_obs, k_next, k_act, k_sub = _aug_keys(key)
    obs = _augment(select_observations(batch["observations"], cfg), k_obs, cfg)
    next_obs = _augment(select_observations(batch["next_observations"], cfg), k_next, cfg)
    actions = jnp.asarray(batch["actions"], jnp.float32)
    rewards = jnp.asarray(batch["rewards"], jnp.float32)
    masks = jnp.asarray(batch["masks"], jnp.float32)
    target, tinfo = critic_target(agent, next_obs, rewards, masks, k_act, k_sub)

    def loss_fn(critic: nets.Params) -> tuple[jax.Array, jax.Array]:
        emb = nets.encode(net, critic["encoder"], obs)  # one pass shared by all heads
        qs = nets.critic_heads(net, critic["heads"], emb, actions)  # (E, B)
        return jnp.mean((qs - target[None]) ** 2), qs

    (loss, qs), grads = jax.value_and_grad(loss_fn, has_aux=True)(agent.critic)
    updates, opt = _critic_opt(cfg).update(grads, agent.critic_opt, agent.critic)
    critic = optax.apply_updates(agent.critic, updates)
    target_critic = optax.incremental_update(critic, agent.target_critic, cfg.tau)
    info = {"critic_loss": loss, "q": qs.mean(), "target_q": tinfo["target_q"],
            "critic_grad_norm": optax.tree.norm(grads)}
    agent = agent.replace(critic=critic, target_critic=target_critic, critic_opt=opt, step=agent.step + 1)
    return agent, info


def _actor_step(agent: RLPDAgent, batch: Batch, key_obs: jax.Array, key_act: jax.Array) -> tuple[RLPDAgent, Info]:
    """Actor + temperature update on the batch's obs, augmented with `key_obs`, encoded by the critic."""
    cfg, net = agent.config, agent.config.network
    obs = _augment(select_observations(batch["observations"], cfg), key_obs, cfg)
    emb = jax.lax.stop_gradient(nets.encode(net, agent.critic["encoder"], obs))  # actor: no encoder grad
    temperature = agent.temperature

    demo = batch.get("demo")
    if cfg.bc_weight and demo is None:
        raise ValueError("bc_weight > 0 needs batch['demo'] (1 on demo rows); allowed: bc_weight=0 without it")

    def actor_loss(actor: nets.Params) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        mean, std = nets.actor_dist(net, actor, emb)
        a, logp = nets.sample_tanh_gaussian(mean, std, key_act)
        q = nets.critic_heads(net, agent.critic["heads"], emb, a).mean(axis=0)  # mean over the ensemble
        bc = jnp.zeros((), jnp.float32)
        if cfg.bc_weight:
            err = jnp.sum((jnp.tanh(mean) - batch["actions"]) ** 2, axis=-1)
            bc = jnp.sum(demo * err) / jnp.maximum(jnp.sum(demo), 1.0)
        return jnp.mean(temperature * logp - q) + cfg.bc_weight * bc, (logp, bc)

    (a_loss, (logp, bc)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(agent.actor)
    a_updates, a_opt = _actor_opt(cfg).update(a_grads, agent.actor_opt, agent.actor)
    entropy = -jax.lax.stop_gradient(logp).mean()

    def temp_loss(raw: jax.Array) -> jax.Array:  # SERL's GEQ Lagrange multiplier on the entropy
        return jax.nn.softplus(raw) * (entropy - cfg.target_entropy_value)

    t_loss, t_grad = jax.value_and_grad(temp_loss)(agent.temp)
    t_updates, t_opt = _temp_opt(cfg).update(t_grad, agent.temp_opt, agent.temp)
    agent = agent.replace(
        actor=optax.apply_updates(agent.actor, a_updates), actor_opt=a_opt,
        temp=optax.apply_updates(agent.temp, t_updates), temp_opt=t_opt, actor_step=agent.actor_step + 1,
    )
    info = {"actor_loss": a_loss, "entropy": entropy, "temperature": jax.nn.softplus(agent.temp),
            "temp_loss": t_loss, **({"bc_loss": bc} if cfg.bc_weight else {})}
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
    """Keep the keys the learner reads (extra keys such as `copy_index` are ignored; `demo` where present)."""
    keys = ("observations", "actions", "rewards", "masks", "next_observations", "demo")
    return {k: batch[k] for k in keys if k in batch}


def update(agent: RLPDAgent, batches: Batch) -> tuple[RLPDAgent, Info]:
    """U = n * critic_actor_ratio critic updates and n actor + temperature updates.

    Each round of `critic_actor_ratio` sub-batches: a critic update on every sub-batch, then the actor and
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
    rounds = jax.tree.map(lambda x: jnp.reshape(x, (n, ratio) + x.shape[1:]), batches)

    def critic_body(a: RLPDAgent, x: tuple[Batch, jax.Array]) -> tuple[RLPDAgent, Info]:
        return _critic_step(a, *x)

    def round_body(a: RLPDAgent, x: tuple[Batch, jax.Array]) -> tuple[RLPDAgent, tuple[Info, Info]]:
        rb, rk = x
        a, c_info = scan_loop(critic_body, a, (rb, rk[:ratio]), ratio, cfg)
        last = jax.tree.map(lambda v: v[-1], rb)
        a, a_info = _actor_step(a, last, _aug_keys(rk[ratio - 1])[0], rk[ratio])
        return a, (c_info, a_info)

    agent, (c_info, a_info) = scan_loop(round_body, agent.replace(rng=rng), (rounds, keys), n, cfg)
    info = {k: jnp.mean(v) for k, v in {**c_info, **a_info}.items()}
    return agent, info


def cpu_unrolls(config: AgentConfig) -> bool:
    """Whether `scan_loop` writes its loop out straight-line: on XLA:CPU for an agent with lax.conv layers
    (image keys, and the "xla" lowering or the ResNet's blocks), where a conv weight gradient inside a while
    loop runs ~20x slower than outside one. PatchConv's matmuls scan at full speed (the trainer's CPU choice)."""
    net = config.network
    has_lax_conv = net.conv_lowering == "xla" or net.encoder == "resnet10"
    return bool(net.image_keys) and has_lax_conv and jax.default_backend() == "cpu"


def scan_loop(body: Callable[[Any, Any], tuple[Any, Any]], carry: Any, xs: Any, length: int,
              config: AgentConfig) -> tuple[Any, Any]:
    """`lax.scan(body, carry, xs, length=length)`, or, where `cpu_unrolls(config)`, the same loop as
    straight-line code (a Python loop, not `unroll=`: JAX keeps a one-trip while loop for length 1)."""
    if not cpu_unrolls(config):
        return jax.lax.scan(body, carry, xs, length=length)
    outs = []
    for i in range(length):
        carry, out = body(carry, None if xs is None else jax.tree.map(lambda v, i=i: v[i], xs))
        outs.append(out)
    return carry, jax.tree.map(lambda *v: jnp.stack(v), *outs)
