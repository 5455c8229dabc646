"""The training loop: one jitted, donated collect-and-update call, and a thin host loop around it.

Owns `Setup` (everything static: env, buffer specs, agent config), `TrainState` (everything that
changes: env state, agent, online and demo buffers, RNG, counters) and the pure step functions:

- `train_iter(setup, ts, learn)`: act in N worlds per seed with `policy.policy_apply` (uniform random
  before learning starts), step the batched env, insert the transitions (reset steps of the delayed
  auto-reset are marked invalid), then `updates_per_iter` critic updates (+ actor updates at the
  critic-to-actor ratio) per seed on 50/50 online/demo batches drawn with the symmetry applied, under
  `lax.scan` inside `agents.rlpd.update`. Seeds are a batch axis of this one step (agents and
  buffers vmapped; the worlds of all seeds stepped and rendered as one flat batch, which is what
  `mjx.render` wants), each with its own RNG stream, so a seed's run does not depend on the others.
- `train_call`: `iters_per_call` iterations under `lax.scan`; this is what gets jitted and donated.
- `eval_round`: the deterministic policy (the very `policy_apply` deploy uses) for one episode per
  world of the eval env (its own world count: all `eval_episodes` in one round where they fit), in a
  `while_loop` that stops once every world's episode has ended.

`Trainer` jits these once each, sharding the seed axis over local devices with `shard_map` when
`num_devices` > 1, plus `init` and the demo rollout (`envs.demos.expert_rollout` on the eval env: one
expert episode per world per call); `run` traces all five first and compiles them ahead of time in
parallel background threads (`Trainer.precompile`). The host loop (`run`)
does demos, evaluation scheduling, logging (JSONL, one row per seed, written per line; CSV at each
eval), learning-curve PNGs, eval GIFs and orbax checkpoints, `--resume`.
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import json
import os
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from symmgrid_mjx import policy as pol
from symmgrid_mjx.agents import networks as nets
from symmgrid_mjx.agents import rlpd
from symmgrid_mjx.buffer import replay
from symmgrid_mjx.envs import BatchedEnv, EnvConfig, get_task, make_env
from symmgrid_mjx.envs import demos as dm
from symmgrid_mjx.envs.base import check_graph_mode
from symmgrid_mjx.symmetry import SymmetryConfig, TransitionLayout
from symmgrid_mjx.training import checkpoint as ckpt
from symmgrid_mjx.training import metrics as mt
from symmgrid_mjx.training.config import TrainConfig, load_run_config, overrides_from_args, resolve_profile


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


class TrainState(struct.PyTreeNode):
    """Leading axis S (seeds on this device) on every field, except `env`: its S * num_worlds worlds
    are one flat batch, seed-major (mjx.render renders one flat world batch per device)."""

    env: Any
    agent: rlpd.RLPDAgent
    online: replay.ReplayState
    demo: replay.ReplayState
    rng: jax.Array
    env_steps: jax.Array  # transitions collected per seed
    updates: jax.Array  # critic updates done per seed


def local_devices(cfg: TrainConfig) -> list:
    devs = jax.local_devices()
    n = len(devs) if cfg.num_devices == 0 else cfg.num_devices
    if n > len(devs):
        raise ValueError(f"num_devices={cfg.num_devices} is invalid; allowed: at most {len(devs)} local devices")
    if cfg.num_seeds % n:
        raise ValueError(f"num_seeds={cfg.num_seeds} does not split over {n} devices; allowed: a multiple of {n}")
    return devs[:n]


def make_setup(cfg: TrainConfig) -> Setup:
    rec = get_task(cfg.task)
    params = rec.params
    cameras = () if cfg.state_only else params.cameras
    env_cfg = EnvConfig(task=cfg.task, image_size=cfg.image_size, cameras=cameras, graph_mode=cfg.graph_mode,
                        impl=cfg.impl)
    devices = local_devices(cfg)
    render_devices = None
    check_graph_mode(cfg.graph_mode, on_this_host=False, sharded=len(devices) > 1)  # the Env checks the host
    if len(devices) > 1 and cameras:
        if devices[0].platform != "gpu":
            raise ValueError("num_devices > 1 with cameras needs GPUs (one render context per GPU); "
                             "allowed on CPU: --state-only")
        render_devices = [f"cuda:{d.local_hardware_id}" for d in devices]
    per_dev = cfg.num_seeds // len(devices)
    env = make_env(env_cfg, cfg.num_worlds * per_dev, render_devices=render_devices)
    batched = BatchedEnv(env)
    # Evaluation gets its own env where its episodes exceed the training worlds, so they run in one round:
    # on a GPU a round costs about the same at 32 or 50 worlds, and 50 episodes on 32 worlds took two.
    eval_worlds = eval_world_count(cfg)
    eval_batched = batched if eval_worlds == cfg.num_worlds else BatchedEnv(
        make_env(env_cfg, eval_worlds * per_dev, render_devices=render_devices))
    layout = TransitionLayout.create(ego_keys=tuple(c for c in cameras if c.startswith("wrist")), exo={})
    if any(not c.startswith("wrist") for c in cameras):
        raise ValueError(f"task {cfg.task!r} has an exocentric camera; its homography is not wired yet")
    sym = SymmetryConfig(
        K=cfg.K, width=cfg.width, frame=cfg.frame, out_of_box=cfg.out_of_box,
        box_low=tuple(params.box_low[:2]), box_high=tuple(params.box_high[:2]), box_frame="base",
    )
    shapes = {c: (cfg.image_size, cfg.image_size, 3) for c in cameras}
    online = replay.ReplaySpec.create(layout, sym, cfg.num_worlds, cfg.online_capacity, shapes,
                                      params.action_dim, capacity_unit=cfg.capacity_unit)
    demo = replay.ReplaySpec.create(layout, sym, 1, cfg.demo_capacity, shapes, params.action_dim)
    agent_cfg = rlpd.AgentConfig(
        action_dim=params.action_dim, image_keys=tuple(cameras), encoder=cfg.encoder,
        compute_dtype=cfg.compute_dtype, critic_actor_ratio=cfg.critic_actor_ratio, conv_lowering=cfg.conv_lowering,
        optimizer_layout=cfg.optimizer_layout, actor_embedding=cfg.actor_embedding,
        target_batching=cfg.target_batching,
        **nets.CONV_TRUNKS[cfg.conv_trunk],
    )
    return Setup(cfg, env, batched, online, demo, agent_cfg, tuple(cameras), per_dev, eval_batched, eval_worlds)


MAX_EVAL_WORLDS = 256  # per seed; more episodes than this run in rounds


def eval_world_count(cfg: TrainConfig) -> int:
    """Worlds per seed of the evaluation env: the training env's where the episodes fit in it (one round,
    no second env), else one world per episode up to MAX_EVAL_WORLDS."""
    if cfg.eval_episodes <= cfg.num_worlds or cfg.num_worlds >= MAX_EVAL_WORLDS:
        return cfg.num_worlds
    return min(cfg.eval_episodes, MAX_EVAL_WORLDS)


def _by_seed(tree: Any, s: int) -> Any:
    """(S * N, ...) world-major leaves -> (S, N, ...)."""
    return jax.tree.map(lambda x: x.reshape((s, -1) + x.shape[1:]), tree)


def _flat(x: jax.Array) -> jax.Array:
    return x.reshape((-1,) + x.shape[2:])


def _world_keys(setup: Setup, keys: jax.Array, n: int | None = None) -> jax.Array:
    """One key per seed -> n (default num_worlds) keys per seed, flattened seed-major (as a lone seed
    would split)."""
    return _flat(jax.vmap(lambda k: jax.random.split(k, n or setup.cfg.num_worlds))(keys))


def init_state(setup: Setup, seeds: jax.Array) -> TrainState:
    """Initial state of the seeds `seeds` (S,), pure."""
    keys = jax.vmap(lambda s: jax.random.split(jax.random.PRNGKey(s), 3))(seeds)
    k_env, k_agent, k_run = keys[:, 0], keys[:, 1], keys[:, 2]
    env_state = setup.batched.reset_worlds(_world_keys(setup, k_env))
    obs = _by_seed(env_state.obs, seeds.shape[0])
    agent = jax.vmap(lambda o, k: rlpd._create(setup.agent_cfg, rlpd._select_obs(o, setup.agent_cfg), k))(
        obs, k_agent)
    stack = lambda x: jnp.broadcast_to(x, seeds.shape + x.shape)  # noqa: E731
    zeros = jnp.zeros(seeds.shape, jnp.int32)
    return TrainState(
        env=env_state, agent=agent, online=jax.tree.map(stack, replay.init(setup.online_spec)),
        demo=jax.tree.map(stack, replay.init(setup.demo_spec)), rng=k_run, env_steps=zeros, updates=zeros,
    )


def _sample_updates(setup: Setup, online: replay.ReplayState, demo: replay.ReplayState, key: jax.Array):
    """(U, B) batches for one seed, each half online, half demos, symmetry applied."""
    u, b = setup.cfg.updates_per_iter, setup.cfg.batch_size
    ko, kd = jax.random.split(key)
    on = replay.sample(setup.online_spec, online, ko, u * (b // 2))
    de = replay.sample(setup.demo_spec, demo, kd, u * (b // 2))
    split = lambda x: x.reshape((u, b // 2) + x.shape[1:])  # noqa: E731
    return jax.tree.map(lambda x, y: jnp.concatenate([split(x), split(y)], 1), on, de)


def seed_updates(setup: Setup, agents: rlpd.RLPDAgent, online: replay.ReplayState, demo: replay.ReplayState,
                 keys: jax.Array) -> tuple[rlpd.RLPDAgent, dict[str, Any]]:
    """`updates_per_iter` critic updates per seed (leading axis S everywhere), on fresh 50/50 batches."""
    batches = jax.vmap(lambda o, d, k: _sample_updates(setup, o, d, k))(online, demo, keys)
    return jax.vmap(rlpd.update)(agents, batches)


def scan_iters(body: Callable[[Any, Any], tuple[Any, Any]], carry: Any, xs: Any, n: int,
               agent_cfg: rlpd.AgentConfig) -> tuple[Any, Any]:
    """`lax.scan(body, carry, xs, length=n)`, written out straight-line on CPU for an agent with convs
    (XLA:CPU runs conv weight gradients ~20x slower inside a loop, see agents.rlpd). A Python loop, not
    `unroll=`: JAX keeps a one-trip while loop for n = 1 even with `unroll=True`."""
    if not rlpd.cpu_unrolls(agent_cfg):
        return jax.lax.scan(body, carry, xs, length=n)
    outs = []
    for i in range(n):
        carry, out = body(carry, None if xs is None else jax.tree.map(lambda v, i=i: v[i], xs))
        outs.append(out)
    return carry, jax.tree.map(lambda *v: jnp.stack(v), *outs)


def train_iter(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """One env step of every world of every seed + (if `learn`) `updates_per_iter` critic updates per
    seed. Pure; seeds are a batch axis (per-seed RNG streams, so a seed's run does not depend on the
    others)."""
    s = ts.rng.shape[0]
    n, a_dim = setup.cfg.num_worlds, setup.agent_cfg.action_dim
    keys = jax.vmap(lambda k: jax.random.split(k, 4))(ts.rng)
    rng, k_act, k_env, k_samp = keys[:, 0], keys[:, 1], keys[:, 2], keys[:, 3]
    obs = _by_seed(ts.env.obs, s)
    if learn:
        actions = jax.vmap(lambda ag, o, k: pol.policy_apply(ag, o, k, deterministic=False))(ts.agent, obs, k_act)
    else:
        actions = jax.vmap(lambda k: jax.random.uniform(k, (n, a_dim), minval=-1.0, maxval=1.0))(k_act)
    new = setup.batched.step_worlds(ts.env, _flat(actions), _world_keys(setup, k_env))
    success = _by_seed(new.metrics["success"], s)
    transition = {
        "observations": obs, "actions": actions, "rewards": _by_seed(new.reward, s),
        "masks": 1.0 - success,  # success terminates; the time limit keeps bootstrapping
        "dones": _by_seed(new.done, s) > 0, "next_observations": _by_seed(new.obs, s),
        "reset_pose": _by_seed(ts.env.info["reset_pose"], s), "valid": _by_seed(new.info["reset_step"], s) == 0,
    }
    online = jax.vmap(lambda st, tr: replay.insert(setup.online_spec, st, tr))(ts.online, transition)
    ts = ts.replace(env=new, online=online, rng=rng, env_steps=ts.env_steps + n)
    info: dict[str, Any] = {"done": _by_seed(new.done, s), "success": success}
    if learn:
        agent, upd = seed_updates(setup, ts.agent, ts.online, ts.demo, k_samp)
        ts = ts.replace(agent=agent, updates=ts.updates + setup.cfg.updates_per_iter)
        info.update({k: jnp.mean(v, axis=tuple(range(1, jnp.ndim(v)))) for k, v in upd.items()})
    return ts, info


def train_call(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """`iters_per_call` iterations under lax.scan (straight-line on CPU with convs, `scan_iters`); info leaves
    come back as (S, iters, ...)."""
    n = setup.cfg.iters_per_call
    ts, info = scan_iters(lambda t, _: train_iter(setup, t, learn), ts, None, n, setup.agent_cfg)
    return ts, jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), info)


EVAL_METRICS = ("success", "goal_distance", "goal_angle")  # env metrics eval records as each episode ends


def eval_round(setup: Setup, agents: rlpd.RLPDAgent, keys: jax.Array):
    """One episode per world of the eval env (N = `eval_worlds` per seed) with the deterministic policy
    (the very `policy_apply` deploy uses). Returns ({name: (S, N)}, frames): `episode_len` and, as each
    episode ended, the env metrics of `EVAL_METRICS` (success in {0, 1}; the TCP's distance (m) and
    angle error (rad) to the goal), and the frames of the first local seed's world 0 (zeros after its
    episode ends). A `while_loop` that stops once every world's episode has ended, so a policy that
    succeeds early makes evaluation cheap."""
    s, n, env = keys.shape[0], setup.eval_worlds, setup.eval_batched
    horizon = setup.env.params.max_episode_steps
    ks = jax.vmap(lambda k: jax.random.split(k, horizon + 1))(keys)  # (S, T + 1, 2)
    step_keys = jnp.moveaxis(ks[:, 1:], 1, 0)  # (T, S, 2)
    s0 = env.reset_worlds(_world_keys(setup, ks[:, 0], n))
    frames0 = {c: jnp.zeros((horizon,) + s0.obs[c].shape[1:], s0.obs[c].dtype) for c in setup.cameras}

    def cond(carry):
        t, _, finished, _, _, _ = carry
        return (t < horizon) & ~jnp.all(finished)

    def body(carry):
        t, st, finished, ended, length, frames = carry
        a = jax.vmap(lambda ag, o: pol.policy_apply(ag, o, deterministic=True))(agents, _by_seed(st.obs, s))
        st = env.step_worlds(st, _flat(a), _world_keys(setup, step_keys[t], n))
        ends = (st.done > 0) & ~finished
        ended = {k: jnp.where(ends, st.metrics[k].astype(jnp.float32), v) for k, v in ended.items()}
        length = jnp.where(finished, length, length + 1)
        frames = {c: frames[c].at[t].set(jnp.where(finished[0], 0, st.obs[c][0])) for c in setup.cameras}
        return t + 1, st, finished | ends, ended, length, frames

    init = (jnp.zeros((), jnp.int32), s0, jnp.zeros(s * n, bool),
            {k: jnp.zeros(s * n, jnp.float32) for k in EVAL_METRICS}, jnp.zeros(s * n, jnp.int32), frames0)
    _, _, _, ended, length, frames = jax.lax.while_loop(cond, body, init)
    stats = {"episode_len": length, **ended}
    return ({k: v.reshape(s, n) for k, v in stats.items()}, jax.tree.map(lambda x: x[None], frames))


class Trainer:
    """Compiled functions for one Setup, each traced once; the seed axis is sharded over local devices
    (shard_map) when `num_devices` > 1, so every device runs whole seeds with their worlds."""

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

            mesh = Mesh(np.asarray(self.devices), ("seeds",))
            seeds = PartitionSpec("seeds")  # every input/output leaf leads with seeds (or seed-major worlds)

            def shard(fn, out_specs):
                return jax.shard_map(fn, mesh=mesh, in_specs=seeds, out_specs=out_specs, check_vma=False)
        else:
            def shard(fn, out_specs):
                return fn
            seeds = None
        self.init = jax.jit(counted("init", shard(lambda sd: init_state(setup, sd), seeds)))
        step_specs = (seeds, seeds)
        self.collect = jax.jit(counted("collect", shard(lambda ts: train_call(setup, ts, False), step_specs)),
                               donate_argnums=0)
        self.train = jax.jit(counted("train", shard(lambda ts: train_call(setup, ts, True), step_specs)),
                             donate_argnums=0)
        self.evaluate = jax.jit(counted("eval", shard(lambda ag, k: eval_round(setup, ag, k), (seeds,) * 2)))
        self.insert_demos = partial(replay.insert_episodes, setup.demo_spec)
        # Demos: one expert episode per eval-env world per call (one device; sharded envs collect on a fresh one).
        self.num_demos = setup.cfg.num_demos or setup.env.params.num_demos
        self.demo_rollout = None if len(self.devices) > 1 else jax.jit(counted("demos", lambda k: dm.expert_rollout(
            setup.eval_batched, k, record=2 * self.num_demos)))  # 2x the demos needed: one round, bounded memory
        self._compiled: dict[Any, Any] = {}  # "demos" / "eval" / learn -> future of the AOT-compiled program

    def precompile(self, ts: TrainState | None = None, demos: bool = True) -> None:
        """Trace `init`, the demo rollout, `evaluate`, `collect` and `train` now and compile them ahead of
        time in background threads, each as soon as it is traced, so the compiles overlap each other and the
        start of the run. Without `ts`, the others are traced against `init`'s abstract output, so nothing
        waits for `init` to compile or run (one device; with a sharded seed axis pass the real state).
        On many cores the slowest compile (`train`) goes first; on few, the order the run needs them.
        `demos=False` (a run whose demo file exists) skips the demo rollout. Idempotent."""
        if self._compiled:
            return
        from concurrent.futures import ThreadPoolExecutor

        many = (os.cpu_count() or 1) >= 8
        pool = ThreadPoolExecutor(max_workers=6 if many else 2, thread_name_prefix="xla-compile")
        keys = jax.random.split(jax.random.PRNGKey(0), self.setup.cfg.num_seeds)
        if ts is None:
            if len(self.devices) > 1:
                raise ValueError("precompile() needs the real TrainState when the seed axis is sharded")
            lo = self.init.lower(self._seeds())
            self._compiled["init"] = pool.submit(lo.compile)
            ts = lo.out_info
        lowerers = {  # tracing stays on this thread
            "demos": (lambda: self.demo_rollout.lower(jax.random.PRNGKey(0))) if demos and self.demo_rollout else None,
            "eval": lambda: self.evaluate.lower(ts.agent, keys),
            False: lambda: self.collect.lower(ts),
            True: lambda: self.train.lower(ts),
        }
        order = (True, False, "demos", "eval") if many else ("demos", "eval", False, True)
        for k in order:
            if lowerers[k] is not None:
                self._compiled[k] = pool.submit(lowerers[k]().compile)
        pool.shutdown(wait=False)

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

    def eval_call(self, agents: rlpd.RLPDAgent, keys: jax.Array):
        """One `eval_round`; the precompiled executable when there is one."""
        if "eval" in self._compiled:
            return self._compiled["eval"].result()(agents, keys)
        return self.evaluate(agents, keys)

    def _seeds(self) -> jax.Array:
        cfg = self.setup.cfg
        return jnp.arange(cfg.seed, cfg.seed + cfg.num_seeds)

    def initial_state(self, seeds: jax.Array | None = None) -> TrainState:
        """`init` for `seeds` (default: the config's; as many as `num_seeds`); the precompiled executable
        when there is one."""
        seeds = self._seeds() if seeds is None else jnp.asarray(seeds, jnp.int32)
        if seeds.shape != (self.setup.cfg.num_seeds,):
            raise ValueError(f"seeds of shape {seeds.shape} are invalid; allowed: ({self.setup.cfg.num_seeds},)")
        if "init" in self._compiled:
            return self._compiled["init"].result()(seeds)
        return self.init(seeds)


# ----------------------------------------------------------------------------------------------
# Host side: logging, plots, checkpoints.


class MetricsLog:
    """JSONL (one os.write per line, O_APPEND: in the file as soon as `write` returns, so a killed run
    keeps every row) + a CSV copy rewritten atomically by `flush` (at each eval and at close; fsync'd
    then). A torn last line (a kill mid-write) is dropped when the log is reopened."""

    def __init__(self, run_dir: Path) -> None:
        self.jsonl = run_dir / "metrics.jsonl"
        self.csv = run_dir / "metrics.csv"
        self.rows: list[dict[str, Any]] = []
        if self.jsonl.exists():
            raw = self.jsonl.read_bytes()
            keep = raw[: raw.rfind(b"\n") + 1] if not raw.endswith(b"\n") else raw
            if keep != raw:
                self.jsonl.write_bytes(keep)
            self.rows = [json.loads(line) for line in keep.decode().splitlines() if line.strip()]
        self.fd = os.open(self.jsonl, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def write(self, row: dict[str, Any]) -> None:
        row = {k: (float(v) if isinstance(v, np.floating | float) else v) for k, v in row.items()}
        os.write(self.fd, (json.dumps(row) + "\n").encode())
        self.rows.append(row)

    def flush(self) -> None:
        """fsync the JSONL and rewrite the CSV (all rows so far) atomically."""
        os.fsync(self.fd)
        keys = sorted({k for r in self.rows for k in r})
        tmp = self.csv.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.csv)

    def close(self) -> None:
        self.flush()
        os.close(self.fd)


def plot_curves(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 3.6))
    seeds = sorted({r.get("seed", 0) for r in rows})
    # the dense progress measures beside the sparse success
    for ax, key, scale, ylabel in ((axes[2], "eval_goal_distance", 100.0, "final goal distance (cm)"),
                                   (axes[3], "eval_goal_angle", 180.0 / np.pi, "final goal angle (deg)")):
        for i, sd in enumerate(seeds):
            ev = [r for r in rows if key in r and r.get("seed", 0) == sd]
            ax.plot([r["env_steps"] for r in ev], [scale * r[key] for r in ev], "o-", color=f"C{i % 10}",
                    label=f"eval s{sd}")
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    for ax, xkey, xlabel in ((axes[0], "env_steps", "env steps"), (axes[1], "wall_s", "wall-clock (s)")):
        for i, sd in enumerate(seeds):
            ev = [r for r in rows if "eval_success" in r and r.get("seed", 0) == sd]
            tr = [r for r in rows if "train_success" in r and r.get("seed", 0) == sd]
            c = f"C{i % 10}"
            if tr:
                ax.plot([r[xkey] for r in tr], [r["train_success"] for r in tr], color=c, alpha=0.35,
                        label=f"train s{sd} (running 50)")
            if ev:
                ax.plot([r[xkey] for r in ev], [r["eval_success"] for r in ev], "o-", color=c,
                        label=f"eval s{sd}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=7)
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    tmp = run_dir / ".learning_curve.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, run_dir / "learning_curve.png")


def _policy_spec(setup: Setup, obs: dict[str, Any]) -> pol.PolicySpec:
    return pol.spec_from_observation(obs, setup.agent_cfg.action_dim, setup.cfg.task, batched=True)


def evaluate(trainer: Trainer, agents, key: jax.Array, episodes: int, record: bool = False):
    """Per seed, the means over exactly `episodes` deterministic episodes of `eval_round`'s stats
    ({name: (S,)}: success rate, episode length, final goal distance (m) and angle (rad)), and the
    frames of seed 0, world 0 when `record`."""
    cfg = trainer.setup.cfg
    parts: list[dict[str, np.ndarray]] = []
    frames = None
    for r in range(-(-episodes // trainer.setup.eval_worlds)):
        keys = jax.random.split(jax.random.fold_in(key, r), cfg.num_seeds)
        stats, fr = trainer.eval_call(agents, keys)
        if record and r == 0:
            frames = jax.tree.map(lambda x: np.asarray(x[0]), fr)
        parts.append({k: np.asarray(v) for k, v in stats.items()})
    means = {k: np.concatenate([p[k] for p in parts], 1)[:, :episodes].mean(1) for k in parts[0]}
    return means, frames


def _write_eval_gif(run_dir: Path, frames: dict[str, Any], cameras: tuple[str, ...]) -> None:
    if not frames or not cameras:
        return
    from symmgrid_mjx.render import media

    arr = {c: np.asarray(frames[c]) for c in cameras}
    lit = np.flatnonzero(np.any([arr[c].reshape(len(arr[c]), -1).any(1) for c in cameras], 0))
    n = int(lit[-1]) + 1 if lit.size else 0  # frames after world 0's episode ended are zeros
    clip = [media.tile([{c: arr[c][t] for c in cameras}], cameras) for t in range(n)]
    media.write_gif(run_dir / "eval.gif", clip, fps=10)


def _demos(trainer: Trainer, run_dir: Path, seed: int, progress: bool) -> list[dict[str, Any]]:
    path = run_dir / "demos.npz"
    if path.is_file():
        eps, _ = dm.load_demos(path)
        return eps
    setup = trainer.setup
    cfg = setup.cfg
    rollout = trainer.demo_call if trainer.demo_rollout is not None else None
    eps, stats = dm.collect_demos(setup.env.config, trainer.num_demos, seed=seed + 10_000, num_worlds=cfg.num_worlds,
                                  progress=progress, rollout=rollout)
    dm.save_demos(path, eps, {"task": cfg.task, "image_size": cfg.image_size, **stats})
    return eps


def _seed_slice(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def run(
    cfg: TrainConfig, resume: bool = False, progress: bool = True, log=print, trainer: Trainer | None = None
) -> dict[str, Any]:
    """Train to `cfg.env_steps` (every seed); returns a summary. Writes everything under `cfg.run_dir`.

    `trainer`: reuse the compiled functions of an earlier run whose config differs at most in
    run_dir, env_steps, eval/checkpoint schedule (sweeps and tests: no recompilation)."""
    from tqdm.auto import tqdm

    run_dir = Path(cfg.run_dir)
    if not resume and any((run_dir / f).exists() for f in ("config.json", "metrics.jsonl", ckpt.CKPT_DIR)):
        raise ValueError(f"run dir {str(run_dir)!r} already holds a run; allowed: a new directory "
                         f"(--run-dir), or --resume {str(run_dir)!r} to continue that run")
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / ".config.json.tmp"
    tmp.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
    os.replace(tmp, run_dir / "config.json")
    t_start = time.perf_counter()
    if trainer is None:
        trainer = Trainer(make_setup(cfg))
    else:
        loose = ("run_dir", "env_steps", "eval_every", "eval_episodes", "checkpoint_every")
        strip = lambda c: {k: v for k, v in c.to_dict().items() if k not in loose}  # noqa: E731
        if strip(trainer.setup.cfg) != strip(cfg):
            raise ValueError("trainer was compiled for a different config; allowed: differences in " + ", ".join(loose))
    setup = trainer.setup
    startup: dict[str, float] = {}  # where the time before the first eval goes

    def lap(name: str) -> None:
        startup[name] = time.perf_counter() - t_start - sum(startup.values())

    lap("setup_s")
    need_demos = not (run_dir / "demos.npz").is_file()  # a resumed run reloads its demos
    if len(trainer.devices) == 1:
        trainer.precompile(demos=need_demos)  # traced against init's abstract output: every compile starts now
        lap("trace_s")
    ts = trainer.initial_state()
    jax.block_until_ready(ts.env_steps)
    lap("init_s")
    if len(trainer.devices) > 1:
        trainer.precompile(ts, demos=need_demos)
        lap("trace_s")
    spec = _policy_spec(setup, jax.device_get(ts.env.obs))  # leading axis: worlds
    wall_offset = 0.0
    if resume:
        if ckpt.latest_checkpoint(run_dir) is None:
            raise ValueError(f"--resume {str(run_dir)!r} has no checkpoint yet; allowed: a run dir with one")
        target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
        restored, meta = ckpt.restore_checkpoint(run_dir, target)
        ts = ts.replace(**restored)
        wall_offset = float(meta["metadata"].get("wall_s", 0.0))
        log(f"resumed from step {int(ts.env_steps[0])} (buffers refill from scratch; see README)")
    eps = _demos(trainer, run_dir, cfg.seed, progress)
    demo = trainer.insert_demos(_seed_slice(ts.demo, 0), eps)  # the same demos for every seed
    lap("demos_s")
    ts = ts.replace(demo=jax.tree.map(lambda x: jnp.broadcast_to(x, (cfg.num_seeds,) + x.shape), demo))
    log_file = MetricsLog(run_dir)
    seeds = list(range(cfg.seed, cfg.seed + cfg.num_seeds))
    recent = [mt.RunningMean(50) for _ in seeds]
    episodes = [0 for _ in seeds]
    random_phase = [0, 0]  # (successes, episodes) while acting uniformly at random (before learning starts)
    per_call = cfg.num_worlds * cfg.iters_per_call
    steps = int(ts.env_steps[0])
    next_eval, next_ckpt = steps, steps + cfg.checkpoint_every
    summary: dict[str, Any] = {}
    bar = tqdm(total=cfg.env_steps, initial=steps, disable=not progress, desc="env steps", unit="step")
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    wall = 0.0
    learn = False
    # Seconds this process spent in the jitted calls (first calls include their compile), cumulative.
    clock = {"eval_s": 0.0, "collect_s": 0.0, "train_s": 0.0}
    try:
        while True:
            steps = int(ts.env_steps[0])
            if steps >= next_eval or steps >= cfg.env_steps:
                record = steps >= cfg.env_steps or steps == 0
                t0 = time.perf_counter()
                ev, frames = evaluate(trainer, ts.agent, jax.random.fold_in(eval_key, steps),
                                      cfg.eval_episodes, record)
                sr, gd, ga = ev["success"], ev["goal_distance"], ev["goal_angle"]
                clock["eval_s"] += time.perf_counter() - t0
                wall = time.perf_counter() - t_start + wall_offset
                if "first_eval_s" not in startup:
                    startup["first_eval_s"] = time.perf_counter() - t0
                    log("startup: " + ", ".join(f"{k} {v:.1f}" for k, v in startup.items()))
                for i, sd in enumerate(seeds):
                    log_file.write({"seed": sd, "env_steps": steps, "updates": int(ts.updates[i]), "wall_s": wall,
                                    "robot_minutes": steps / 10.0 / 60.0,
                                    **{f"eval_{k}": float(v[i]) for k, v in ev.items()},
                                    "eval_episodes": cfg.eval_episodes,
                                    **clock})
                log_file.flush()
                plot_curves(run_dir, log_file.rows)
                if record:
                    _write_eval_gif(run_dir, frames, setup.cameras)
                seen = [r.value for r in recent if len(r)]
                bar.set_postfix(eval=f"{sr.mean():.2f}", train=f"{np.mean(seen):.2f}" if seen else "-")
                rate = np.round(sr.astype(np.float64), 2).tolist()
                cm = np.round(100 * gd.astype(np.float64), 1).tolist()
                deg = np.round(np.degrees(ga.astype(np.float64)), 1).tolist()
                log(f"eval @ {steps} env steps, {wall:.0f} s: success {rate}, final goal distance {cm} cm, "
                    f"angle {deg} deg ({cfg.eval_episodes} episodes per seed)")
                summary = {"env_steps": steps, "eval_success": float(sr.mean()),
                           "eval_success_per_seed": [float(x) for x in sr],
                           "eval_goal_distance": float(gd.mean()), "eval_goal_angle": float(ga.mean()),
                           "wall_s": wall}
                next_eval = steps + cfg.eval_every
                if steps >= cfg.env_steps:
                    break
            # Sizes only (a slice of the whole buffer would copy its frames); once learning, always.
            learn = learn or int(jax.vmap(partial(replay.size, setup.online_spec))(ts.online)[0]) >= cfg.learning_starts
            t0 = time.perf_counter()
            ts, info = trainer.step(ts, learn)
            info = jax.device_get(info)
            clock["train_s" if learn else "collect_s"] += time.perf_counter() - t0
            wall = time.perf_counter() - t_start + wall_offset
            for i, sd in enumerate(seeds):
                done, succ = np.asarray(info["done"][i]), np.asarray(info["success"][i])
                ended = done > 0
                if ended.any():
                    recent[i].add(*succ[ended].tolist())
                    episodes[i] += int(ended.sum())
                    if not learn:
                        random_phase[0] += int((succ[ended] > 0).sum())
                        random_phase[1] += int(ended.sum())
                row = {"seed": sd, "env_steps": int(ts.env_steps[i]), "updates": int(ts.updates[i]),
                       "wall_s": wall, "robot_minutes": int(ts.env_steps[i]) / 10.0 / 60.0,
                       "episodes": episodes[i], "train_success": recent[i].value if len(recent[i]) else 0.0}
                row.update({k: float(np.mean(v[i])) for k, v in info.items()
                            if k not in ("done", "success", "reward")})
                log_file.write(row)
            bar.update(per_call)
            if int(ts.env_steps[0]) >= next_ckpt:
                _save(run_dir, ts, spec, wall, cfg)
                next_ckpt += cfg.checkpoint_every
    finally:
        bar.close()
        log_file.close()
    _save(run_dir, ts, spec, wall, cfg)
    summary.update(startup=startup, run_dir=str(run_dir), trace_counts=dict(trainer.trace_counts), episodes=episodes,
                   clock=clock,
                   train_success=[r.value if len(r) else 0.0 for r in recent],
                   random_policy_success=random_phase[0] / random_phase[1] if random_phase[1] else None,
                   random_policy_episodes=random_phase[1])
    return summary


def _save(run_dir: Path, ts: TrainState, spec: pol.PolicySpec, wall: float, cfg: TrainConfig) -> None:
    """Stacked training state of every seed; the deployable policy is the first seed's."""
    state = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
    ckpt.save_checkpoint(run_dir, int(ts.env_steps[0]), state, policy=_seed_slice(ts.agent, 0).policy_params(),
                         spec=spec, metadata={"wall_s": wall, "task": cfg.task, "K": cfg.K, "width": cfg.width,
                                              "seeds": list(range(cfg.seed, cfg.seed + cfg.num_seeds)),
                                              "rng": np.asarray(jax.device_get(ts.rng)).tolist()})


def _fresh_dir(base: str) -> str:
    """`base` if it does not exist yet, else the first free `base_2`, `base_3`, ..."""
    name, i = base, 1
    while Path(name).exists():
        i += 1
        name = f"{base}_{i}"
    return name


def main(args: argparse.Namespace) -> None:
    """`python -m symmgrid_mjx train ...` (errors surface as one-line ValueErrors; the CLI exits 2)."""
    if args.resume:
        cfg = load_run_config(args.resume)
        extra = overrides_from_args(args)
        if "env_steps" in extra:  # the one setting a resume may change: train further
            cfg = dataclasses.replace(cfg, env_steps=extra["env_steps"])
        cfg = dataclasses.replace(cfg, run_dir=str(args.resume))
    else:
        over = overrides_from_args(args)
        platform = jax.default_backend()
        cfg = resolve_profile(over, "gpu" if platform == "gpu" else "cpu")
        if "run_dir" not in over:  # default name; a second run gets _2, _3, ... instead of mixing with the first
            cfg = dataclasses.replace(cfg, run_dir=_fresh_dir(f"runs/{cfg.task}_K{cfg.K}_W{cfg.width:g}_s{cfg.seed}"))
        physics = "MuJoCo C" if cfg.impl == "c" else "MJX-Warp"
        print(f"profile: {cfg.resolved_profile} (backend {platform}): {cfg.num_worlds} worlds ({physics}), "
              f"{cfg.image_size}^2 images, batch {cfg.batch_size}, {cfg.updates_per_iter} critic updates per "
              f"step of all worlds, {cfg.env_steps} env steps, eval {cfg.eval_episodes} episodes every "
              f"{cfg.eval_every}; run dir {cfg.run_dir}", flush=True)
    summary = run(cfg, resume=bool(args.resume))
    print(json.dumps({k: v for k, v in summary.items() if k != "trace_counts"}), flush=True)
