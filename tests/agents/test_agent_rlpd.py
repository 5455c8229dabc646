"""RLPD agent: critic learning, the subset-min target, temperature direction, gradient routing, config."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from agent_testutil import A, B, make_batch, tiny_agent, tiny_config

from symmgrid_mjx.agents import AgentConfig, RLPDAgent, networks, rlpd, update, update_actor, update_critic

UPDATE = jax.jit(update)
UPDATE_CRITIC = jax.jit(update_critic)
UPDATE_ACTOR = jax.jit(update_actor)
TARGET = jax.jit(rlpd.critic_target)
# update()'s pieces, jitted (by-hand checks of its options; eagerly, every small op would compile alone)
CRITIC_STEP = jax.jit(rlpd._critic_step)
CRITIC_STEP_EMB = jax.jit(rlpd._critic_step_emb)
ACTOR_STEP = jax.jit(rlpd._actor_step)
BATCH_TARGET = jax.jit(rlpd._batch_target)
AUG_OBS = jax.jit(lambda obs, key, cfg: rlpd._augment(rlpd._select_obs(obs, cfg), key, cfg), static_argnums=2)
ENCODE = jax.jit(networks.encode, static_argnums=0)


def _by_hand_keys(agent: RLPDAgent, u: int) -> tuple[RLPDAgent, jax.Array]:
    """update()'s key recipe for one round of u critic updates: the agent with its new rng, and the
    u critic keys followed by the round's actor-sample key."""
    rng, key = jax.random.split(agent.rng)
    return agent.replace(rng=rng), jax.random.split(key, (1, u + 1))[0]


def _stack(batches: list[dict]) -> dict:
    return jax.tree.map(lambda *xs: np.stack(xs), *batches)


def test_critic_loss_falls_on_fixed_batch_and_counters_advance() -> None:
    agent = tiny_agent()
    batches = _stack([make_batch(s) for s in range(8)])  # U=8 -> 2 rounds of (4 critic + 1 actor)
    losses = []
    for _ in range(25):
        agent, info = UPDATE(agent, batches)
        losses.append(float(info["critic_loss"]))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses
    assert int(agent.step) == 25 * 8 and int(agent.actor_step) == 25 * 2


def test_unrolled_update_matches_scanned_update() -> None:
    agent = tiny_agent()
    batches = _stack([make_batch(s) for s in range(4)])
    unrolled = agent.replace(config=tiny_config(update_loop="unroll"))
    a, info_a = UPDATE(agent, batches)
    b, info_b = UPDATE(unrolled, batches)
    assert int(a.step) == int(b.step) == 4 and int(a.actor_step) == int(b.actor_step) == 1
    for x, y in zip(jax.tree.leaves((a, info_a)), jax.tree.leaves((b, info_b)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=1e-5)


def test_auto_loops_unroll_on_cpu_only_with_convs() -> None:
    from symmgrid_mjx.training import loop

    assert jax.default_backend() == "cpu"
    pixels, state = tiny_config(), tiny_config(image_keys=())
    assert rlpd.cpu_unrolls(pixels) and not rlpd.cpu_unrolls(state)
    def body(c, x):
        return c * 2.0 + x, c

    def iters(cfg, n):
        return lambda c: loop.scan_iters(body, c, jnp.arange(n, dtype=jnp.float32), n, cfg)

    for n in (1, 3):  # n = 1 too: lax.scan keeps a one-trip while loop there, even with unroll=True
        straight, scanned = str(jax.make_jaxpr(iters(pixels, n))(1.0)), str(jax.make_jaxpr(iters(state, n))(1.0))
        assert "scan[" not in straight and "while[" not in straight and "scan[" in scanned
        for x, y in zip(jax.tree.leaves(iters(pixels, n)(1.0)), jax.tree.leaves(iters(state, n)(1.0)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # "auto" updates: scanned for a state-only agent, straight-line with images.
    batches = _stack([make_batch(s) for s in range(4)])
    jaxpr = {k: str(jax.make_jaxpr(update)(tiny_agent(image_keys=keys, update_loop="auto"), batches))
             for k, keys in (("state", ()), ("pixels", ("wrist_1", "wrist_2")))}
    assert "scan[" in jaxpr["state"] and "scan[" not in jaxpr["pixels"]


def test_update_rejects_u_not_multiple_of_ratio() -> None:
    batches = _stack([make_batch(s) for s in range(6)])
    with pytest.raises(ValueError, match="multiple of critic_actor_ratio=4"):
        update(tiny_agent(), batches)


def test_flat_optimizer_layout_is_the_same_adam() -> None:
    batches = _stack([make_batch(s) for s in range(4)])
    tree, _ = UPDATE(tiny_agent(), batches)
    flat, _ = UPDATE(tiny_agent(optimizer_layout="flat"), batches)
    assert len(jax.tree.leaves(flat.critic_opt)) < len(jax.tree.leaves(tree.critic_opt))  # one mu, one nu
    for x, y in zip(jax.tree.leaves((tree.critic, tree.target_critic, tree.actor, tree.temp)),
                    jax.tree.leaves((flat.critic, flat.target_critic, flat.actor, flat.temp)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)


def test_reused_actor_embedding_is_the_last_critic_updates_own() -> None:
    """actor_embedding="reuse": the critic updates are unchanged and the actor reads the embedding that the
    round's last critic update computed (pre-update encoder, that update's augmentation)."""
    fresh, reuse = tiny_agent(), tiny_agent(actor_embedding="reuse")
    batches = _stack([make_batch(s) for s in range(4)])  # one round: 4 critic updates + 1 actor update
    out_fresh, _ = UPDATE(fresh, batches)
    out_reuse, info = UPDATE(reuse, batches)
    assert int(out_reuse.step) == 4 and int(out_reuse.actor_step) == 1 and np.isfinite(float(info["actor_loss"]))
    for x, y in zip(jax.tree.leaves(out_fresh.critic), jax.tree.leaves(out_reuse.critic), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)
    # By hand, with update()'s key recipe.
    a, keys = _by_hand_keys(reuse, 4)
    sub = [jax.tree.map(lambda v, i=i: v[i], rlpd._strip(batches)) for i in range(4)]
    for i in range(3):
        a, _ = CRITIC_STEP(a, sub[i], keys[i])
    k_obs = rlpd._aug_keys(keys[3])[0]
    emb_pre = ENCODE(a.config.network, a.critic["encoder"], AUG_OBS(sub[3]["observations"], k_obs, a.config))
    a, _, emb = CRITIC_STEP_EMB(a, sub[3], keys[3])
    np.testing.assert_allclose(np.asarray(emb), np.asarray(emb_pre), rtol=1e-5, atol=1e-6)
    a, _ = ACTOR_STEP(a, sub[3], k_obs, keys[4], emb_pre)
    for x, y in zip(jax.tree.leaves(a.actor), jax.tree.leaves(out_reuse.actor), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    assert any(not np.allclose(x, y, rtol=0, atol=1e-7) for x, y in
               zip(jax.tree.leaves(out_fresh.actor), jax.tree.leaves(out_reuse.actor), strict=True))


def test_per_call_targets_come_from_the_initial_agent() -> None:
    """target_batching="per_call": every sub-batch's target is the one the call's initial agent gives it."""
    agent = tiny_agent(target_batching="per_call")
    batches = _stack([make_batch(s) for s in range(4)])  # one round: 4 critic updates + 1 actor update
    out, _ = UPDATE(agent, batches)
    a, keys = _by_hand_keys(agent, 4)
    sub = [jax.tree.map(lambda v, i=i: v[i], rlpd._strip(batches)) for i in range(4)]
    targets = [BATCH_TARGET(a, sub[i], keys[i])[0] for i in range(4)]  # all from the initial agent
    for i in range(4):
        a, _ = CRITIC_STEP(a, sub[i], keys[i], targets[i])
    a, _ = ACTOR_STEP(a, sub[3], rlpd._aug_keys(keys[3])[0], keys[4])
    for x, y in zip(jax.tree.leaves((a.critic, a.actor)), jax.tree.leaves((out.critic, out.actor)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    moved = BATCH_TARGET(a.replace(actor=out.actor), sub[3], keys[3])[0]  # a later agent's target differs
    assert not np.allclose(np.asarray(moved), np.asarray(targets[3]), rtol=0, atol=1e-6)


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
        ("encoder", "vit", "conv | resnet10"),
        ("tau", 0.0, "(0, 1]"),
        ("critic_lr", -1.0, "finite > 0"),
        ("critic_actor_ratio", 0, "int >= 1"),
        ("compute_dtype", "float16", "float32 | bfloat16"),
        ("update_loop", "while", "auto | scan | unroll"),
        ("camera_batching", "fused", "stacked | per_camera"),
        ("conv_lowering", "fft", "pad_stem | s2d_stem | stem_patches | patches | xla"),
        ("conv_strides", (2,), "as many as conv_features"),
        ("conv_kernel_sizes", (3, 3), "one for every layer, or as many as conv_features"),
        ("optimizer_layout", "sharded", "tree | flat"),
        ("actor_embedding", "stale", "fresh | reuse"),
        ("target_batching", "late", "per_update | per_call"),
    ],
)
def test_bad_config_one_line_error(field: str, value: object, allowed: str) -> None:
    with pytest.raises(ValueError) as e:
        AgentConfig(**{field: value})
    msg = str(e.value)
    assert "\n" not in msg and f"{field}={value!r}" in msg and allowed in msg


def test_default_config_is_serls() -> None:
    c = AgentConfig()
    assert (c.num_critics, c.critic_subsample_size, c.discount, c.tau) == (10, 2, 0.96, 0.005)
    assert (c.actor_lr, c.critic_lr, c.temp_lr, c.init_temperature) == (3e-4, 3e-4, 3e-4, 1e-2)
    assert c.hidden_dims == (256, 256) and c.critic_actor_ratio == 4 and not c.backup_entropy
    assert c.num_spatial_blocks == 8 and c.bottleneck_dim == 256 and c.proprio_latent_dim == 64
    assert c.augment_pad == 4 and c.target_entropy_value == -3.0
    assert AgentConfig.from_dict(c.to_dict()) == c
    assert abs(float(tiny_agent().temperature) - 1e-2) < 1e-7
