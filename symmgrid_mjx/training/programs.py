"""The training run's jitted programs: pure functions of a static `Setup` and a `TrainState` pytree.

- `train_iter(setup, ts, learn)`: `steps_per_update` times: act in N worlds per run with
  `policy.policy_apply` (uniform random before learning starts), step the batched env, insert the
  transitions (reset steps of the delayed auto-reset are marked invalid); then `updates_per_iter` critic
  updates (+ actor updates at the critic-to-actor ratio) per run on 50/50 online/demo batches drawn with
  the symmetry applied (`agents.rlpd.update`). Runs are a batch axis of this one step (agents and online
  buffers vmapped, the demo buffer shared; the worlds of all runs stepped and rendered as one flat batch),
  each with its own RNG stream, K, width and buffer capacity as data, so a run does not depend on the
  others and a grid of (K, W, seed) is one program. Fixed (exocentric) cameras' images are stored once per real
  transition and warped per sampled copy with the config's M (`transition_layout`); acting and eval never warp.
  A reset-free task (relocation) trains P = `Env.num_policies` policies per run, one per direction
  (`info["task_id"]`), as a second batch axis (P = 1 otherwise): each world acts with its episode's policy,
  each episode goes whole into that policy's online buffer (`replay.insert(..., active=)`), each policy
  has its own demo buffer and is updated once its own buffer holds `learning_starts` transitions.
- `train_call`: `iters_per_call` iterations; this is what gets jitted and donated.
- `eval_round`: the deterministic policy (the very `policy_apply` deploy uses), one episode per world of
  the eval env, in a `while_loop` that stops once every world's episode has ended.

`Trainer` jits these once each (plus `init` and the demo rollout), sharding the seed axis over local
devices with `shard_map` when `run.devices` > 1, and can trace all of them up front and compile them in
background threads (`Trainer.precompile`). The host loop that calls them is `training.runner`.
"""

from __future__ import annotations

import collections
import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from symmgrid_mjx import policy as pol
from symmgrid_mjx import reward as rw
from symmgrid_mjx.agents import rlpd
from symmgrid_mjx.buffer import replay
from symmgrid_mjx.envs import BatchedEnv, make_env
from symmgrid_mjx.envs import demos as dm
from symmgrid_mjx.symmetry import GridParams, TransitionLayout
from symmgrid_mjx.training import encoder
from symmgrid_mjx.training.config import TrainConfig


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Static pieces of a run (hashable by identity, so it can be closed over in jit)."""

    cfg: TrainConfig
    env: Any  # envs.Env over all local worlds (seeds_per_device x num_worlds)
    batched: BatchedEnv
    online_spec: replay.ReplaySpec
    demo_spec: replay.ReplaySpec
    agent_cfg: rlpd.AgentConfig
    cameras: tuple[str, ...]
    seeds_per_device: int
    eval_batched: BatchedEnv  # `eval_worlds` worlds per seed (the training env itself where they agree)
    eval_worlds: int
    policies: int  # P: policies per run (one per direction of a reset-free task, else 1)
    # Pretrained camera encoders every agent starts from (`run.encoder_weights`; host arrays), and their folder.
    cameras_init: dict[str, Any] | None = None
    encoder_dir: str = ""


class TrainState(struct.PyTreeNode):
    """Leading axis S (runs on this device; "seeds" when only seeds differ) on every field, except `env`:
    its S * num_worlds worlds are one flat batch, run-major (mjx.render renders one flat world batch per
    device); `agent`, `online` and `updates`: S * P rows, run-major (`by_policy`); and `demo`: (P,), one
    buffer per policy that the runs share."""

    env: Any
    agent: rlpd.RLPDAgent
    online: replay.ReplayState
    demo: replay.ReplayState  # (P,): no run axis
    grid: GridParams  # each run's K and width
    rng: jax.Array
    env_steps: jax.Array  # transitions collected per seed
    updates: jax.Array  # critic updates done per (run, policy)


def local_devices(cfg: TrainConfig) -> list:
    devs = jax.local_devices()
    n = len(devs) if cfg.run.devices == 0 else cfg.run.devices
    if n > len(devs):
        raise ValueError(f"devices={cfg.run.devices} is invalid; allowed: at most {len(devs)} local devices")
    if cfg.run.num_seeds % n:
        raise ValueError(f"num_seeds={cfg.run.num_seeds} does not split over {n} devices; allowed: a multiple of {n}")
    return devs[:n]


def conv_lowering(platform: str, rows: int) -> str:
    """The encoders' conv lowering (`NetworkConfig.conv_lowering`; the same function either way) for `rows`
    agents vmapped on one device (seeds x policies): "patches" on a CPU (the updates then scan instead of
    being written out, `rlpd.cpu_unrolls`: a smaller program, no slower) and where rows are vmapped (lax.conv
    would become grouped convs); else "xla"."""
    return "patches" if platform == "cpu" or rows > 1 else "xla"


def make_setup(cfg: TrainConfig) -> Setup:
    """Build the envs, buffer specs and agent config of a run (compiles the MuJoCo model; no jit yet)."""
    run, cameras = cfg.run, cfg.env.camera_names
    devices = local_devices(cfg)
    render_devices = None
    if len(devices) > 1 and cameras:
        if devices[0].platform != "gpu":
            raise ValueError("devices > 1 with cameras needs GPUs (one render context per GPU); allowed on CPU: "
                             "--cameras ''")
        render_devices = [f"cuda:{d.local_hardware_id}" for d in devices]
    per_dev = run.num_seeds // len(devices)
    reward_fn = image_reward(cfg)  # a missing or mismatched classifier fails before any compile
    env = make_env(cfg.env, run.num_worlds * per_dev, render_devices=render_devices)
    batched = BatchedEnv(env, reward_fn)
    # Evaluation gets its own env where its episodes exceed the training worlds, so they run in one round.
    eval_worlds = eval_world_count(cfg)
    eval_batched = batched if eval_worlds == run.num_worlds else BatchedEnv(
        make_env(cfg.env, eval_worlds * per_dev, render_devices=render_devices), reward_fn)
    layout = transition_layout(cfg)
    shapes = {c: (cfg.env.image_size, cfg.env.image_size, 3) for c in cameras}
    action_dim = cfg.agent.network.action_dim
    # One allocation for every run's buffer, whatever its K: the largest real capacity any K gives (K = 1), capped
    # at what a run can insert; each run's own capacity is data (`Rows.capacity`).
    capacity = replay.real_capacity(run.online_capacity, run.capacity_unit, 1)
    online = replay.ReplaySpec.create(layout, cfg.symmetry, run.num_worlds, capacity, shapes, action_dim,
                                      max_transitions=cfg.max_transitions())
    demo = replay.ReplaySpec.create(layout, cfg.symmetry, 1, run.demo_capacity, shapes, action_dim)
    lowering = conv_lowering(devices[0].platform, per_dev * env.num_policies)
    agent_cfg = dataclasses.replace(cfg.agent, network=dataclasses.replace(cfg.agent.network, conv_lowering=lowering))
    cameras_init, encoder_dir = encoder.initial_encoder(cfg.run.encoder_weights, batched, agent_cfg.network,
                                                        cfg.agent.augment_pad)
    return Setup(cfg, env, batched, online, demo, agent_cfg, tuple(cameras), per_dev, eval_batched, eval_worlds,
                 env.num_policies, cameras_init, encoder_dir)


def transition_layout(cfg: TrainConfig) -> TransitionLayout:
    """The buffer's layout: wrist cameras egocentric (stored once, never warped), every other camera exocentric
    with the config's M (stored once per real transition, warped per sampled copy; the policy never warps)."""
    exo = {c: np.reshape(m, (3, 3)) for c, m in cfg.symmetry.exo_homographies}
    return TransitionLayout.create(ego_keys=tuple(c for c in cfg.env.camera_names if c not in exo), exo=exo)


def image_reward(cfg: TrainConfig) -> Any:
    """`run.reward`'s image reward for `BatchedEnv` (None: the task's privileged one): the classifier in
    `run.classifier`, checked against the run's task, image size and cameras, applied on the device."""
    if cfg.run.reward != "classifier":
        return None
    clf = rw.load_classifier(cfg.run.classifier)
    clf.spec.check_compatible(cfg.task, cfg.env.image_size, tuple(cfg.env.camera_names), repr(cfg.run.classifier))
    return lambda images: rw.classifier_success(clf, images)


def online_capacities(cfg: TrainConfig) -> list[int]:
    """Each run's online buffer capacity in real transitions (virtual entries // K^2 when so counted)."""
    return [replay.real_capacity(cfg.run.online_capacity, cfg.run.capacity_unit, k) for k, _, _ in cfg.rows()]


MAX_EVAL_WORLDS = 256  # per seed; more episodes than this run in rounds


def eval_world_count(cfg: TrainConfig) -> int:
    """Worlds per seed of the evaluation env: the training env's where the episodes fit in it (one round,
    no second env), else one world per episode up to MAX_EVAL_WORLDS."""
    run = cfg.run
    if run.eval_episodes <= run.num_worlds or run.num_worlds >= MAX_EVAL_WORLDS:
        return run.num_worlds
    return min(run.eval_episodes, MAX_EVAL_WORLDS)


def by_seed(tree: Any, s: int) -> Any:
    """(S * N, ...) world-major leaves -> (S, N, ...)."""
    return jax.tree.map(lambda x: x.reshape((s, -1) + x.shape[1:]), tree)


def flat_worlds(x: jax.Array) -> jax.Array:
    return x.reshape((-1,) + x.shape[2:])


def by_policy(tree: Any, p: int) -> Any:
    """(S * P, ...) run-major rows -> (S, P, ...)."""
    return jax.tree.map(lambda x: x.reshape((-1, p) + x.shape[1:]), tree)


def flat_policies(tree: Any) -> Any:
    """(S, P, ...) -> (S * P, ...)."""
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)


def policy_keys(key: jax.Array, p: int) -> jax.Array:
    """One key per policy of a run: the run's own key when P = 1 (so single-policy runs draw as before)."""
    return key[None] if p == 1 else jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(p))


def world_keys(setup: Setup, keys: jax.Array, n: int | None = None) -> jax.Array:
    """One key per seed -> n (default num_worlds) keys per seed, flattened seed-major (as a lone seed
    would split)."""
    return flat_worlds(jax.vmap(lambda k: jax.random.split(k, n or setup.cfg.run.num_worlds))(keys))


class Rows(struct.PyTreeNode):
    """The batch axis's rows as data: seed (S,) int32, the symmetry grid (S,) and the online capacity (S,)."""

    seed: jax.Array
    grid: GridParams
    capacity: jax.Array


def rows_of(cfg: TrainConfig) -> Rows:
    """Every run of `cfg` as `Rows` (host arrays)."""
    rows = cfg.rows()
    return Rows(seed=np.array([sd for _, _, sd in rows], np.int32),
                grid=GridParams(K=np.array([k for k, _, _ in rows], np.int32),
                                width=np.array([w for _, w, _ in rows], np.float32)),
                capacity=np.array(online_capacities(cfg), np.int32))


def init_state(setup: Setup, rows: Rows) -> TrainState:
    """Initial state of the runs `rows` (S,), pure. Runs that share a seed share their initial worlds,
    agent parameters and RNG stream (common random numbers across K and W). A reset-free task starts
    world w on tray w % P (forward and backward alike)."""
    seeds, p = rows.seed, setup.policies
    keys = jax.vmap(lambda s: jax.random.split(jax.random.PRNGKey(s), 3))(seeds)
    k_env, k_agent, k_run = keys[:, 0], keys[:, 1], keys[:, 2]
    n_all = seeds.shape[0] * setup.cfg.run.num_worlds
    trays = jnp.arange(n_all, dtype=jnp.int32) % p if p > 1 else None
    env_state = setup.batched.reset_worlds(world_keys(setup, k_env), trays)
    obs = by_seed(env_state.obs, seeds.shape[0])
    init = lambda o, kk: rlpd.init_agent(setup.agent_cfg, o, kk, setup.cameras_init)  # noqa: E731
    agent = jax.vmap(lambda o, k: jax.vmap(lambda kk: init(o, kk))(policy_keys(k, p)))(obs, k_agent)
    online = jax.vmap(lambda c: replay.init(setup.online_spec, c))(jnp.repeat(rows.capacity, p))
    zeros = jnp.zeros(seeds.shape, jnp.int32)
    return TrainState(
        env=env_state, agent=flat_policies(agent), online=online,
        demo=jax.vmap(lambda _: replay.init(setup.demo_spec))(jnp.arange(p)), grid=rows.grid, rng=k_run,
        env_steps=zeros, updates=jnp.zeros(seeds.shape[0] * p, jnp.int32),
    )


def _sample_updates(setup: Setup, online: replay.ReplayState, demo: replay.ReplayState, grid: GridParams,
                    key: jax.Array, u: int):
    """(u, B) batches for one run, each half online, half demos, the run's symmetry applied to both."""
    b = setup.cfg.run.batch_size
    ko, kd = jax.random.split(key)
    on = replay.sample(setup.online_spec, online, ko, u * (b // 2), grid=grid)
    de = replay.sample(setup.demo_spec, demo, kd, u * (b // 2), grid=grid)
    split = lambda x: x.reshape((u, b // 2) + x.shape[1:])  # noqa: E731
    batch = jax.tree.map(lambda x, y: jnp.concatenate([split(x), split(y)], 1), on, de)
    return {**batch, "demo": jnp.broadcast_to(jnp.repeat(jnp.arange(2, dtype=jnp.float32), b // 2), (u, b))}


def seed_updates(setup: Setup, agents: rlpd.RLPDAgent, online: replay.ReplayState, demo: replay.ReplayState,
                 grid: GridParams, keys: jax.Array) -> tuple[rlpd.RLPDAgent, jax.Array, dict[str, Any]]:
    """`updates_per_iter` critic updates per (run, policy) (`agents`/`online` S * P rows, `demo` (P,),
    `grid`/`keys` (S,)), on fresh 50/50 batches, in rounds of `critic_actor_ratio` (each round's batches
    sampled just before it, so the sampled images in memory are one round's, not the whole iteration's: 56
    updates of 20 runs at 128^2 would otherwise hold 65 GB). With P > 1, a policy whose online buffer holds
    fewer than `learning_starts` transitions is left as it is (its direction may not have come up yet).
    Returns the agents, which rows updated (S * P,) bool and the update info of the policies that updated
    (`updated_mean`: a policy left as it is reports an update it discarded)."""
    p, ratio = setup.policies, setup.agent_cfg.critic_actor_ratio
    rounds = setup.cfg.run.updates_per_iter // ratio
    on = by_policy(online, p)
    if p == 1:  # the host starts learning once run 0 holds learning_starts; every run inserts alike
        ready = jnp.ones((grid.K.shape[0], 1), bool)
    else:
        ready = jax.vmap(jax.vmap(lambda o: replay.size(setup.online_spec, o)))(on) >= setup.cfg.run.learning_starts
    # (rounds, S, P, 2): per policy, its rounds' keys
    round_keys = jnp.moveaxis(jax.vmap(lambda k: jax.vmap(lambda kp: jax.random.split(kp, rounds))(
        policy_keys(k, p)))(keys), 2, 0)

    def one_round(ag: rlpd.RLPDAgent, k: jax.Array):
        def run_batches(o_s, g, k_s):  # one run's P policies; the demo buffer of each policy
            return jax.vmap(lambda o, d, kk: _sample_updates(setup, o, d, g, kk, ratio))(o_s, demo, k_s)

        batches = jax.vmap(run_batches)(on, grid, k)
        new, info = jax.vmap(jax.vmap(rlpd.update))(ag, batches)
        keep = lambda a, b: jnp.where(ready.reshape(ready.shape + (1,) * (a.ndim - 2)), a, b)  # noqa: E731
        return jax.tree.map(keep, new, ag), info

    agents, info = rlpd.scan_loop(one_round, by_policy(agents, p), round_keys, rounds, setup.agent_cfg)
    return flat_policies(agents), ready.reshape(-1), updated_mean(info, ready)


def updated_mean(info: dict[str, jax.Array], ready: jax.Array) -> dict[str, jax.Array]:
    """{name: (S,)}: each (rounds, S, P) update info averaged over rounds and the policies `ready` (S, P) marks as
    updated, or over all P in a run where none is."""
    w = jnp.where(jnp.any(ready, 1, keepdims=True), ready, True).astype(jnp.float32)
    return jax.tree.map(lambda v: jnp.sum(jnp.mean(v, 0) * w, 1) / jnp.sum(w, 1), info)


def collect_step(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """One env step of every world of every run, inserted into each run's online buffer."""
    s, p = ts.rng.shape[0], setup.policies
    n, a_dim = setup.cfg.run.num_worlds, setup.agent_cfg.network.action_dim
    keys = jax.vmap(lambda k: jax.random.split(k, 3))(ts.rng)
    rng, k_act, k_env = keys[:, 0], keys[:, 1], keys[:, 2]
    obs = by_seed(ts.env.obs, s)
    if learn:
        def act(ag, o, k, owner):  # every policy of the run on every world; each world takes its episode's
            a = jax.vmap(lambda a_p: pol.policy_apply(a_p, o, k, deterministic=False))(ag)  # (P, N, A)
            return jnp.take_along_axis(a, owner[None, :, None], 0)[0]

        actions = jax.vmap(act)(by_policy(ts.agent, p), obs, k_act, _owners(setup, ts.env, s))
    else:
        actions = jax.vmap(lambda k: jax.random.uniform(k, (n, a_dim), minval=-1.0, maxval=1.0))(k_act)
    new = setup.batched.step_worlds(ts.env, flat_worlds(actions), world_keys(setup, k_env))
    success = by_seed(new.metrics["success"], s)  # privileged
    dones = by_seed(new.done, s) > 0
    terminated = dones & (by_seed(new.info["truncation"], s) == 0)  # the reward's success (privileged or image)
    transition = {
        "observations": obs, "actions": actions, "rewards": by_seed(new.reward, s),
        "masks": 1.0 - (dones if setup.cfg.run.masks == "serl" else terminated).astype(jnp.float32),
        "dones": dones, "next_observations": by_seed(new.obs, s),
        "reset_pose": by_seed(ts.env.info["reset_pose"], s), "valid": by_seed(new.info["reset_step"], s) == 0,
    }
    # Each episode goes to the buffer of the policy acting in it; a reset step (invalid) opens the new episode's.
    owner = _owners(setup, new, s)  # (S, N)

    def insert_run(on_s, tr, own):
        return jax.vmap(lambda st, i: replay.insert(setup.online_spec, st, tr, active=own == i))(on_s, jnp.arange(p))

    online = flat_policies(jax.vmap(insert_run)(by_policy(ts.online, p), transition, owner))
    ts = ts.replace(env=new, online=online, rng=rng, env_steps=ts.env_steps + n)
    # A false positive: the reward's success where the privileged one says no (0 under the privileged reward).
    return ts, {"done": by_seed(new.done, s), "success": success, "policy": owner,
                "false_positive": (terminated & (success < 1)).astype(jnp.float32)}


def _owners(setup: Setup, env_state: Any, s: int) -> jax.Array:
    """(S, N) int32: the policy of each world's episode (its `task_id` for a reset-free task, else 0)."""
    if setup.policies == 1:
        return jnp.zeros((s, setup.cfg.run.num_worlds), jnp.int32)
    return by_seed(env_state.info["task_id"], s).astype(jnp.int32)


def train_iter(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """`steps_per_update` collect steps (the policy fixed meanwhile, as SERL's actor between parameter
    pulls) + (if `learn`) `updates_per_iter` critic updates per run. Pure; info's `done`/`success` are
    (S, steps_per_update, N)."""
    steps = setup.cfg.run.steps_per_update
    ts, info = rlpd.scan_loop(lambda t, _: collect_step(setup, t, learn), ts, None, steps, setup.agent_cfg)
    info = {k: jnp.moveaxis(v, 0, 1) for k, v in info.items()}
    if learn:
        keys = jax.vmap(jax.random.split)(ts.rng)
        ts, k_samp = ts.replace(rng=keys[:, 0]), keys[:, 1]
        agent, updated, upd = seed_updates(setup, ts.agent, ts.online, ts.demo, ts.grid, k_samp)
        ts = ts.replace(agent=agent, updates=ts.updates + setup.cfg.run.updates_per_iter * updated)
        info.update({k: jnp.mean(v, axis=tuple(range(1, jnp.ndim(v)))) for k, v in upd.items()})
    return ts, info


def train_call(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """`iters_per_call` iterations under lax.scan (`rlpd.scan_loop`: straight-line on XLA:CPU with convs); info leaves
    come back as (S, iters, ...)."""
    n = setup.cfg.run.iters_per_call
    ts, info = rlpd.scan_loop(lambda t, _: train_iter(setup, t, learn), ts, None, n, setup.agent_cfg)
    return ts, jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), info)


EVAL_METRICS = ("success", "goal_distance", "goal_angle")  # env metrics eval records as each episode ends


def eval_round(setup: Setup, agents: rlpd.RLPDAgent, keys: jax.Array, policy: jax.Array):
    """One episode per world of the eval env (N = `eval_worlds` per seed) with the deterministic policy
    (the very `policy_apply` deploy uses) of row `policy` (a traced int: a reset-free task's direction,
    every world starting on that tray; 0 otherwise). Returns ({name: (S, N)}, frames): `episode_len`, as each
    episode ended the env metrics of `EVAL_METRICS` (success in {0, 1}; the TCP's distance (m) and
    angle error (rad) to the goal), each of the task's `PEAK_METRICS` at its episode maximum, and the frames
    of the first local seed's world 0 (zeros after its episode ends). A `while_loop` that stops once every
    world's episode has ended, so a policy that succeeds early makes evaluation cheap."""
    s, n, env = keys.shape[0], setup.eval_worlds, setup.eval_batched
    horizon = setup.env.params.max_episode_steps
    agents = jax.tree.map(lambda x: jnp.take(x, policy, axis=1), by_policy(agents, setup.policies))
    ks = jax.vmap(lambda k: jax.random.split(k, horizon + 1))(keys)  # (S, T + 1, 2)
    step_keys = jnp.moveaxis(ks[:, 1:], 1, 0)  # (T, S, 2)
    trays = jnp.full((s * n,), policy, jnp.int32) if setup.policies > 1 else None
    s0 = env.reset_worlds(world_keys(setup, ks[:, 0], n), trays)
    frames0 = {c: jnp.zeros((horizon,) + s0.obs[c].shape[1:], s0.obs[c].dtype) for c in setup.cameras}
    peaks = setup.env.task.PEAK_METRICS

    def cond(carry):
        t, _, finished, _, _, _ = carry
        return (t < horizon) & ~jnp.all(finished)

    def body(carry):
        t, st, finished, ended, length, frames = carry
        a = jax.vmap(lambda ag, o: pol.policy_apply(ag, o, deterministic=True))(agents, by_seed(st.obs, s))
        st = env.step_worlds(st, flat_worlds(a), world_keys(setup, step_keys[t], n))
        ends = (st.done > 0) & ~finished
        ended = {k: jnp.where(ends, st.metrics[k].astype(jnp.float32), v) if k in EVAL_METRICS
                 else jnp.where(finished, v, jnp.maximum(v, st.metrics[k])) for k, v in ended.items()}
        length = jnp.where(finished, length, length + 1)
        frames = {c: frames[c].at[t].set(jnp.where(finished[0], 0, st.obs[c][0])) for c in setup.cameras}
        return t + 1, st, finished | ends, ended, length, frames

    init = (jnp.zeros((), jnp.int32), s0, jnp.zeros(s * n, bool),
            {k: jnp.zeros(s * n, jnp.float32) for k in EVAL_METRICS + peaks}, jnp.zeros(s * n, jnp.int32), frames0)
    _, _, _, ended, length, frames = jax.lax.while_loop(cond, body, init)
    stats = {"episode_len": length, **ended}
    return ({k: v.reshape(s, n) for k, v in stats.items()}, jax.tree.map(lambda x: x[None], frames))


def check_memory(compiled: Any, what: str, device: Any) -> None:
    """A one-line ValueError where the compiled program needs more of `device`'s memory than JAX may use
    (`memory_stats()["bytes_limit"]`), before it runs into an out-of-memory error mid-run; a device that
    reports no limit (the CPU) passes. Need: arguments + outputs not aliased to them (the donated state) +
    temporaries, per device."""
    limit = (device.memory_stats() or {}).get("bytes_limit")
    mem = compiled.memory_analysis()
    if not limit or mem is None:
        return
    args, temp = mem.argument_size_in_bytes, mem.temp_size_in_bytes
    need = args + mem.output_size_in_bytes - mem.alias_size_in_bytes + temp
    if need > limit:
        def gib(b: int) -> str:
            return f"{b / 2**30:.1f} GiB" if b >= 2**29 else f"{b / 2**20:.0f} MiB"

        raise ValueError(f"the {what} program needs {gib(need)} on {device.device_kind} ({gib(args)} of state, "
                         f"{gib(temp)} temporary), more than the {gib(limit)} JAX may use; allowed: fewer runs a "
                         "program (study --parallel-runs), fewer worlds or env steps, smaller images, or a device "
                         "with more memory")


class Trainer:
    """Compiled functions for one Setup, each traced once; the run axis is sharded over local devices
    (shard_map) when `num_devices` > 1, so every device runs whole runs with their worlds (the shared demo
    buffer is replicated)."""

    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        self.trace_counts: collections.Counter = collections.Counter()
        self.devices = local_devices(setup.cfg)

        def counted(name, fn):
            def wrapper(*a):
                self.trace_counts[name] += 1
                return fn(*a)
            return wrapper

        if len(self.devices) > 1:
            from jax.sharding import Mesh, PartitionSpec

            mesh = Mesh(np.asarray(self.devices), ("runs",))
            seeds, whole = PartitionSpec("runs"), PartitionSpec()  # every leaf leads with runs (or run-major
            # worlds), but the demo buffers
            state = TrainState(env=seeds, agent=seeds, online=seeds, demo=whole, grid=seeds, rng=seeds,
                               env_steps=seeds, updates=seeds)

            def shard(fn, in_specs, out_specs):
                return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
        else:
            def shard(fn, in_specs, out_specs):
                return fn
            seeds = state = whole = None
        self.init = jax.jit(counted("init", shard(lambda rows: init_state(setup, rows), seeds, state)))
        step_specs = (state, seeds)
        self.collect = jax.jit(counted("collect", shard(lambda ts: train_call(setup, ts, False), (state,),
                                                        step_specs)), donate_argnums=0)
        self.train = jax.jit(counted("train", shard(lambda ts: train_call(setup, ts, True), (state,), step_specs)),
                             donate_argnums=0)
        self.evaluate = jax.jit(counted("eval", shard(lambda ag, k, p: eval_round(setup, ag, k, p),
                                                      (seeds, seeds, whole),
                                                      (seeds,) * 2)))
        self._mesh = mesh if len(self.devices) > 1 else None
        # Demos: one expert episode per eval-env world per call (one device; sharded envs collect on a fresh one).
        self.num_demos = setup.cfg.run.num_demos or setup.env.params.num_demos
        self.demo_rollout = None if len(self.devices) > 1 else jax.jit(counted("demos", lambda k: dm.expert_rollout(
            setup.eval_batched, k, record=2 * self.num_demos)))  # 2x the demos needed: one round, bounded memory
        self._compiled: dict[Any, Any] = {}  # "demos" / "eval" / learn -> future of the AOT-compiled program

    def precompile(self, ts: TrainState | None = None, demos: bool = True) -> None:
        """Trace `init`, the demo rollout, `evaluate`, `collect` and `train` now and compile them ahead of
        time in background threads, each as soon as it is traced, so the compiles overlap each other and the
        start of the run. Without `ts`, the others are traced against `init`'s abstract output, so nothing
        waits for `init` to compile or run (one device; with a sharded seed axis pass the real state).
        On many cores the slowest compile (`train`) goes first; on few, the order the run needs them (the
        untrained policy's evaluation comes before the demos).
        `demos=False` (a run whose demo file exists) skips the demo rollout. Idempotent."""
        if self._compiled:
            return
        from concurrent.futures import ThreadPoolExecutor

        many = (os.cpu_count() or 1) >= 8
        pool = ThreadPoolExecutor(max_workers=6 if many else 2, thread_name_prefix="xla-compile")
        keys = jax.random.split(jax.random.PRNGKey(0), self.setup.cfg.run.num_seeds)
        if ts is None:
            if len(self.devices) > 1:
                raise ValueError("precompile() needs the real TrainState when the seed axis is sharded")
            lo = self.init.lower(self._rows())
            self._compiled["init"] = pool.submit(self._compile, lo, "init")
            ts = lo.out_info
        lowerers = {  # tracing stays on this thread
            "demos": (lambda: self.demo_rollout.lower(jax.random.PRNGKey(0))) if demos and self.demo_rollout else None,
            "eval": lambda: self.evaluate.lower(ts.agent, keys, jnp.zeros((), jnp.int32)),
            False: lambda: self.collect.lower(ts),
            True: lambda: self.train.lower(ts),
        }
        order = (True, False, "eval", "demos") if many else ("eval", "demos", False, True)
        names = {"demos": "demo rollout", "eval": "eval", False: "collect", True: "train"}
        for k in order:
            if lowerers[k] is not None:
                self._compiled[k] = pool.submit(self._compile, lowerers[k](), names[k])
        pool.shutdown(wait=False)

    def _compile(self, lowered: Any, what: str) -> Any:
        compiled = lowered.compile()
        check_memory(compiled, what, self.devices[0])
        return compiled

    def insert_demos(self, demo: replay.ReplayState, episodes: list[dict[str, Any]],
                     task_ids: list[int] | None = None) -> replay.ReplayState:
        """The episodes loaded into the shared demo buffers (P,): episode i into policy `task_ids[i]`'s
        (default: all into policy 0's); replicated over the devices when sharded."""
        p = self.setup.policies
        if self.setup.cfg.run.masks == "serl":  # demo files store 1 - terminated; SERL's demos 1 - done
            episodes = [dict(e, masks=1.0 - np.asarray(e["dones"], np.float32)) for e in episodes]
        ids = [0] * len(episodes) if task_ids is None else [int(i) for i in task_ids]
        if len(ids) != len(episodes) or not all(0 <= i < p for i in ids):
            raise ValueError(f"demo task_ids={ids[:8]!r}... are invalid for {len(episodes)} episodes; allowed: one "
                             f"per episode in 0..{p - 1}")
        mine = [[e for e, i in zip(episodes, ids, strict=True) if i == k] for k in range(p)]
        if p > 1 and not all(mine):
            raise ValueError(f"demos per policy {[len(m) for m in mine]} are invalid; allowed: at least one each")
        parts = [replay.insert_episodes(self.setup.demo_spec, jax.tree.map(lambda x, k=k: x[k], demo), mine[k])
                 for k in range(p)]
        demo = jax.tree.map(lambda *x: jnp.stack(x), *parts)
        if self._mesh is not None:
            from jax.sharding import NamedSharding, PartitionSpec

            demo = jax.device_put(demo, NamedSharding(self._mesh, PartitionSpec()))
        return demo

    def step(self, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
        """One `train` (learn) or `collect` call; the precompiled executable when there is one."""
        if learn in self._compiled:
            return self._compiled[learn].result()(ts)
        return (self.train if learn else self.collect)(ts)

    def demo_call(self, key: jax.Array) -> dict[str, Any]:
        """One `expert_rollout` on the eval env; the precompiled executable when there is one."""
        if "demos" in self._compiled:
            return self._compiled["demos"].result()(key)
        return self.demo_rollout(key)

    def eval_call(self, agents: rlpd.RLPDAgent, keys: jax.Array, policy: int = 0):
        """One `eval_round` of policy row `policy`; the precompiled executable when there is one."""
        p = jnp.asarray(policy, jnp.int32)
        if "eval" in self._compiled:
            return self._compiled["eval"].result()(agents, keys, p)
        return self.evaluate(agents, keys, p)

    def _rows(self) -> Rows:
        return jax.tree.map(jnp.asarray, rows_of(self.setup.cfg))

    def initial_state(self, seeds: jax.Array | None = None, rows: Rows | None = None) -> TrainState:
        """`init` for `rows` (default: the config's runs), or for their K and W with other `seeds` (as many as
        the runs); the precompiled executable when there is one."""
        rows = self._rows() if rows is None else jax.tree.map(jnp.asarray, rows)
        if rows.seed.shape != (self.setup.cfg.run.num_seeds,):
            raise ValueError(f"{rows.seed.shape[0]} runs are invalid; allowed: {self.setup.cfg.run.num_seeds}")
        if seeds is not None:
            seeds = jnp.asarray(seeds, jnp.int32)
            if seeds.shape != rows.seed.shape:
                raise ValueError(f"seeds of shape {seeds.shape} are invalid; allowed: {rows.seed.shape}")
            rows = rows.replace(seed=seeds)
        if "init" in self._compiled:
            return self._compiled["init"].result()(rows)
        return self.init(rows)
