"""RLPD agent: critic learning, the loop rule, the subset-min target, temperature direction, gradient routing,
init, config validation and its JSON round trip."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from agent_testutil import A, B, make_batch, tiny_agent, tiny_config

from symmgrid_mjx.agents import (
    AgentConfig,
    NetworkConfig,
    RLPDAgent,
    init_agent,
    networks,
    rlpd,
    select_observations,
    update,
    update_actor,
    update_critic,
)

UPDATE = jax.jit(update)
UPDATE_CRITIC = jax.jit(update_critic)
UPDATE_ACTOR = jax.jit(update_actor)
TARGET = jax.jit(rlpd.critic_target)


def _stack(batches: list[dict]) -> dict:
    return jax.tree.map(lambda *xs: np.stack(xs), *batches)


def _two_rounds() -> dict:
    return _stack([make_batch(s) for s in range(8)])  # U=8 -> 2 rounds of (4 critic + 1 actor)


@pytest.mark.slow
def test_critic_loss_falls_on_fixed_batch_and_counters_advance() -> None:
    agent = tiny_agent()
    batches = _two_rounds()
    losses = []
    for _ in range(25):
        agent, info = UPDATE(agent, batches)
        losses.append(float(info["critic_loss"]))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses
    assert int(agent.step) == 25 * 8 and int(agent.actor_step) == 25 * 2


def test_loops_unroll_on_cpu_only_with_convs() -> None:
    assert jax.default_backend() == "cpu"
    pixels, state = tiny_config(), tiny_config(image_keys=())
    assert rlpd.cpu_unrolls(pixels) and not rlpd.cpu_unrolls(state)
    # PatchConv's matmuls scan (the trainer's CPU lowering); the ResNet keeps lax.conv in its blocks.
    assert not rlpd.cpu_unrolls(tiny_config(conv_lowering="patches"))
    assert rlpd.cpu_unrolls(tiny_config(conv_lowering="patches", encoder="resnet10"))

    def body(c, x):
        return c * 2.0 + x, c

    def iters(cfg, n):
        return lambda c: rlpd.scan_loop(body, c, jnp.arange(n, dtype=jnp.float32), n, cfg)

    for n in (1, 3):  # n = 1 too: lax.scan keeps a one-trip while loop there, even with unroll=True
        straight, scanned = str(jax.make_jaxpr(iters(pixels, n))(1.0)), str(jax.make_jaxpr(iters(state, n))(1.0))
        assert "scan[" not in straight and "while[" not in straight and "scan[" in scanned
        for x, y in zip(jax.tree.leaves(iters(pixels, n)(1.0)), jax.tree.leaves(iters(state, n)(1.0)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # updates: scanned for a state-only agent, straight-line with images.
    batches = _stack([make_batch(s) for s in range(4)])
    jaxpr = {k: str(jax.make_jaxpr(update)(tiny_agent(image_keys=keys), batches))
             for k, keys in (("state", ()), ("pixels", ("wrist_1", "wrist_2")))}
    assert "scan[" in jaxpr["state"] and "scan[" not in jaxpr["pixels"]


@pytest.mark.slow
def test_scanned_update_matches_straight_line_update(monkeypatch: pytest.MonkeyPatch) -> None:
    """The update lax.scan runs elsewhere computes what the straight-line one does on XLA:CPU."""
    agent = tiny_agent()
    batches = _two_rounds()
    a, info_a = UPDATE(agent, batches)  # the compile of the test above
    monkeypatch.setattr(rlpd, "cpu_unrolls", lambda config: False)
    b, info_b = jax.jit(lambda ag, bt: update(ag, bt))(agent, batches)  # a new function: traced afresh
    assert int(a.step) == int(b.step) == 8 and int(a.actor_step) == int(b.actor_step) == 2
    for x, y in zip(jax.tree.leaves((a, info_a)), jax.tree.leaves((b, info_b)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=1e-5)


def test_update_rejects_u_not_multiple_of_ratio() -> None:
    batches = _stack([make_batch(s) for s in range(6)])
    with pytest.raises(ValueError, match="multiple of critic_actor_ratio=4"):
        update(tiny_agent(), batches)


def test_init_agent_is_pure_and_vmaps_over_seeds() -> None:
    """init_agent under jit(vmap) over seed keys (the training loop's layout) = RLPDAgent.create per seed."""
    cfg = tiny_config(image_keys=())  # state-only: the pytree kinds are the same, the compile is small
    obs = {"state": np.zeros((1, 19), np.float32), "wrist_1": np.zeros((1, 4, 4, 3), np.uint8)}  # extra key
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    both = jax.jit(jax.vmap(lambda k: init_agent(cfg, obs, k)))(keys)
    for i in range(2):
        one = RLPDAgent.create(cfg, obs, keys[i])
        for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(both), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[i])
    assert both.config == cfg and len(jax.tree.leaves(one.critic_opt)) < len(jax.tree.leaves(one.critic))  # flat
    with pytest.raises(ValueError, match=r"must be \(B, H, W, C\)"):
        RLPDAgent.create(tiny_config(), {**make_batch(0)["observations"], "wrist_1": np.zeros((4, 4, 3), np.uint8)})


def test_select_observations_keeps_what_the_networks_read() -> None:
    obs = make_batch(0)["observations"]
    assert list(select_observations({**obs, "extra": 1}, tiny_config())) == ["wrist_1", "wrist_2", "state"]
    assert list(select_observations(obs, tiny_config(use_proprio=False))) == ["wrist_1", "wrist_2"]
    with pytest.raises(ValueError, match=r"lack keys \['wrist_2'\]"):
        select_observations({k: v for k, v in obs.items() if k != "wrist_2"}, tiny_config())


def _with_constant_target_heads(agent: RLPDAgent, values: list[float]) -> RLPDAgent:
    heads = jax.tree.map(lambda x: x, agent.target_critic["heads"])
    out = heads["params"]["out"]
    out["kernel"] = jnp.zeros_like(out["kernel"])
    out["bias"] = jnp.asarray(values, jnp.float32)[:, None]
    return agent.replace(target_critic={**agent.target_critic, "heads": heads})


def test_target_is_min_over_random_subset_of_two_heads() -> None:
    values = [3.0, 1.0, 2.0, 0.5]  # head outputs; any pair's min is in {0.5, 1, 2}, never 3 or the mean
    agent = _with_constant_target_heads(tiny_agent(), values)
    nxt = make_batch(1)["next_observations"]
    rewards = jnp.linspace(0.0, 1.0, B)
    masks = jnp.asarray(np.arange(B) % 2, jnp.float32)
    seen = set()
    for i in range(30):
        k1, k2 = jax.random.split(jax.random.PRNGKey(100 + i))
        target, _ = TARGET(agent, nxt, rewards, masks, k1, k2)
        m = np.asarray((target - rewards) / 0.96)[masks == 1]
        np.testing.assert_allclose(np.asarray(target)[masks == 0], np.asarray(rewards)[masks == 0])
        np.testing.assert_allclose(m, m[0], atol=1e-5)  # one subset per batch, no entropy term
        seen.add(round(float(m[0]), 4))
    assert seen <= {0.5, 1.0, 2.0}, seen
    assert len(seen) >= 2  # not always the min over all heads (0.5)


def test_temperature_moves_towards_target_entropy() -> None:
    base = tiny_agent()
    batch = make_batch(2)

    def with_log_std(bias: float) -> RLPDAgent:  # zero mean, constant std
        actor = jax.tree.map(lambda x: x, base.actor)
        for name, b in (("log_std", bias), ("mean", 0.0)):
            layer = actor["params"][name]
            layer["kernel"] = jnp.zeros_like(layer["kernel"])
            layer["bias"] = jnp.full_like(layer["bias"], b)
        return base.replace(actor=actor)

    target = base.config.target_entropy_value
    assert target == -A / 2
    low, info_low = UPDATE_ACTOR(with_log_std(-8.0), batch)  # near-deterministic: entropy << target
    assert float(info_low["entropy"]) < target
    assert float(low.temperature) > float(base.temperature)
    high, info_high = UPDATE_ACTOR(with_log_std(0.0), batch)  # std 1: entropy ~ +3 > target
    assert float(info_high["entropy"]) > target
    assert float(high.temperature) < float(base.temperature)


def test_actor_update_leaves_encoder_alone_and_critic_update_trains_it() -> None:
    agent = tiny_agent()
    batch = make_batch(3)
    after_actor, _ = UPDATE_ACTOR(agent, batch)
    for a, b in zip(jax.tree.leaves(agent.critic), jax.tree.leaves(after_actor.critic), strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in
               zip(jax.tree.leaves(agent.actor), jax.tree.leaves(after_actor.actor), strict=True))
    after_critic, _ = UPDATE_CRITIC(agent, batch)
    enc0, enc1 = agent.critic["encoder"], after_critic.critic["encoder"]
    pairs = zip(jax.tree.leaves(enc0), jax.tree.leaves(enc1), strict=True)
    assert any(not np.array_equal(a, b) for a, b in pairs)
    tau = agent.config.tau
    for new, old, tgt in zip(jax.tree.leaves(after_critic.critic), jax.tree.leaves(agent.target_critic),
                             jax.tree.leaves(after_critic.target_critic), strict=True):
        want = tau * np.asarray(new) + (1 - tau) * np.asarray(old)
        np.testing.assert_allclose(tgt, want, rtol=1e-5, atol=1e-7)


def test_agent_starts_from_pretrained_cameras_and_a_frozen_trunk_stays() -> None:
    """`init_agent(..., cameras)` puts the pretrained camera encoders in the critic (and its target); with
    freeze_trunk a critic update moves the layers above the trunk but not the trunk."""
    donor = tiny_agent(seed=1).critic["encoder"]["params"]
    cams = {k: v for k, v in donor.items() if k.startswith("image_")}
    cfg = tiny_config(freeze_trunk=True)
    agent = init_agent(cfg, make_batch(0)["observations"], jax.random.PRNGKey(0), cams)
    for k in cams:
        for tree in (agent.critic, agent.target_critic):
            for a, b in zip(jax.tree.leaves(tree["encoder"]["params"][k]), jax.tree.leaves(cams[k]), strict=True):
                np.testing.assert_array_equal(a, b)
    own = tiny_agent(seed=0).critic["encoder"]["params"]["proprio"]["kernel"]
    np.testing.assert_array_equal(agent.critic["encoder"]["params"]["proprio"]["kernel"], own)  # the rest: its own
    after, _ = UPDATE_CRITIC(agent, make_batch(3))
    for k in cams:
        before_k, after_k = agent.critic["encoder"]["params"][k], after.critic["encoder"]["params"][k]
        for a, b in zip(jax.tree.leaves(before_k["trunk"]), jax.tree.leaves(after_k["trunk"]), strict=True):
            np.testing.assert_array_equal(a, b)
        assert not np.array_equal(before_k["spatial"]["kernel"], after_k["spatial"]["kernel"])


def test_bc_weight_pulls_the_mean_action_to_the_demo_rows_actions() -> None:
    """With bc_weight > 0 the actor's mean action moves to the stored actions of the rows marked demo (and only
    those rows count); bc_weight = 0 is SERL's loss; a BC agent without the demo marks is refused."""
    batch = {**make_batch(5), "demo": np.r_[np.zeros(B // 2), np.ones(B // 2)].astype(np.float32)}
    obs = select_observations(batch["observations"], tiny_config())

    def demo_error(agent: RLPDAgent) -> float:
        emb = networks.encode(agent.config.network, agent.critic["encoder"], obs)
        mean, _ = networks.actor_dist(agent.config.network, agent.actor, emb)
        return float(np.mean(np.sum((np.tanh(mean) - batch["actions"]) ** 2, -1)[B // 2:]))

    errors = {}
    for w in (0.0, 10.0):
        agent = tiny_agent(bc_weight=w)
        for _ in range(150):
            agent, info = UPDATE_ACTOR(agent, batch)
        errors[w] = demo_error(agent)
        assert ("bc_loss" in info) == (w > 0)
    start = demo_error(tiny_agent())
    assert errors[10.0] < 0.5 * start and errors[10.0] < 0.5 * errors[0.0], (start, errors)
    with pytest.raises(ValueError, match="needs batch\\['demo'\\]"):
        UPDATE_ACTOR(tiny_agent(bc_weight=1.0), make_batch(5))


def test_ensemble_params_are_stacked_and_distinct() -> None:
    agent = tiny_agent()
    kernels = agent.critic["heads"]["params"]["mlp"]["dense0"]["kernel"]
    assert kernels.shape[0] == agent.config.num_critics
    assert not np.allclose(kernels[0], kernels[1])


def test_bf16_compute_keeps_fp32_params_and_close_outputs() -> None:
    agent = tiny_agent()
    obs = make_batch(4)["observations"]
    cfg32 = agent.config.network
    cfg16 = tiny_config(compute_dtype="bfloat16").network
    enc = jax.jit(networks.encode, static_argnums=0)
    e32, e16 = enc(cfg32, agent.critic["encoder"], obs), enc(cfg16, agent.critic["encoder"], obs)
    assert e16.dtype == jnp.float32 and e32.shape == e16.shape
    assert float(jnp.max(jnp.abs(e32 - e16))) < 0.1
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(agent.critic))


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("discount", 1.5, "[0, 1]"),
        ("num_critics", 0, "int >= 1"),
        ("critic_subsample_size", 11, "1..num_critics (10)"),
        ("tau", 0.0, "(0, 1]"),
        ("critic_lr", -1.0, "finite > 0"),
        ("critic_actor_ratio", 0, "int >= 1"),
        ("next_obs_encoder", "ema", "target, online"),
        ("bc_weight", -1.0, "a finite number >= 0"),
        ("network", {"encoder": "conv"}, "a NetworkConfig"),
    ],
)
def test_bad_agent_config_one_line_error(field: str, value: object, allowed: str) -> None:
    with pytest.raises(ValueError) as e:
        AgentConfig(**{field: value})
    msg = str(e.value)
    assert "\n" not in msg and f"{field}={value!r} is invalid; allowed: {allowed}" in msg


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("encoder", "vit", "conv, resnet10"),
        ("compute_dtype", "float16", "float32, bfloat16"),
        ("conv_trunk", "patch8", "default, patch4"),
        ("conv_lowering", "stem_patches", "xla, patches"),
        ("conv_features", (), "one or more ints >= 1"),
        ("hidden_dims", (0,), "one or more ints >= 1"),
        ("action_dim", 0, "int >= 1"),
        ("image_keys", ("state",), "non-empty camera names other than 'state'"),
    ],
)
def test_bad_network_config_one_line_error(field: str, value: object, allowed: str) -> None:
    with pytest.raises(ValueError) as e:
        NetworkConfig(**{field: value})
    msg = str(e.value)
    assert "\n" not in msg and f"{field}={value!r} is invalid; allowed: {allowed}" in msg


def test_network_config_cross_field_checks_and_trunks() -> None:
    want = r"^conv_features=\(8, 8\) is invalid; allowed: 4 layers for conv_trunk='patch4'$"
    with pytest.raises(ValueError, match=want):
        NetworkConfig(conv_trunk="patch4", conv_features=(8, 8))
    with pytest.raises(ValueError, match="^use_proprio=False is invalid; allowed: True when there are no image_keys$"):
        NetworkConfig(image_keys=(), use_proprio=False)
    assert NetworkConfig(conv_features=(8, 8)).conv_layers == ((8, 3, 2), (8, 3, 2))
    assert NetworkConfig(conv_trunk="patch4").conv_layers == ((32, 4, 4), (32, 3, 2), (32, 3, 2), (32, 3, 1))


def test_default_config_is_serls_and_round_trips_through_json() -> None:
    c = AgentConfig()
    assert (c.num_critics, c.critic_subsample_size, c.discount, c.tau) == (10, 2, 0.96, 0.005)
    assert (c.actor_lr, c.critic_lr, c.temp_lr, c.init_temperature) == (3e-4, 3e-4, 3e-4, 1e-2)
    n = c.network
    assert n.hidden_dims == (256, 256) and c.critic_actor_ratio == 4 and not c.backup_entropy
    assert n.num_spatial_blocks == 8 and n.bottleneck_dim == 256 and n.proprio_latent_dim == 64
    assert c.augment_pad == 4 and c.target_entropy_value == -3.0
    assert n.conv_trunk == "default" and n.conv_lowering == "xla" and n.conv_layers == ((32, 3, 2),) * 4
    other = AgentConfig(network=NetworkConfig(image_keys=("front",), action_dim=7, conv_trunk="patch4",
                                              compute_dtype="bfloat16", hidden_dims=(64,)), target_entropy=-1.0)
    for cfg in (c, other, tiny_config()):
        d = json.loads(json.dumps(cfg.to_dict()))
        assert isinstance(d["network"], dict) and isinstance(d["network"]["image_keys"], list)
        assert AgentConfig.from_dict(d) == cfg and hash(AgentConfig.from_dict(d)) == hash(cfg)
        assert NetworkConfig.from_dict(d["network"]) == cfg.network
    with pytest.raises(ValueError, match="update_loop"):
        AgentConfig.from_dict({**c.to_dict(), "update_loop": "scan"})
    with pytest.raises(ValueError, match="conv_strides"):
        NetworkConfig.from_dict({**n.to_dict(), "conv_strides": [2, 2, 2, 2]})
    assert abs(float(tiny_agent().temperature) - 1e-2) < 1e-7
