"""The training loop: one jitted, donated collect-and-update call, and a thin host loop around it.

Owns `Setup` (everything static: env, buffer specs, agent config), `TrainState` (everything that
changes: env state, agent, online and demo buffers, RNG, counters) and the pure step functions:

- `train_iter(setup, ts, learn)`: act in N worlds with `policy.policy_apply` (uniform random before
  learning starts), step the batched env, insert the N transitions (reset steps of the delayed
  auto-reset are marked invalid), then `updates_per_iter` critic updates (+ actor updates at the
  critic-to-actor ratio) on 50/50 online/demo batches drawn with the symmetry applied, under
  `lax.scan` inside `agents.rlpd.update`. Pure: `jax.vmap` over seeds works on it.
- `train_call`: `iters_per_call` iterations under `lax.scan`; this is what gets jitted and donated.
- `eval_round`: the deterministic policy (the very `policy_apply` deploy uses) for one episode per
  world.

The host loop (`run`) does demos, evaluation scheduling, logging (JSONL + CSV, flushed per line),
learning-curve PNGs, eval GIFs and orbax checkpoints, with `--resume`.
"""

from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import json
import os
import time
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from symmgrid_mjx import policy as pol
from symmgrid_mjx.agents import rlpd
from symmgrid_mjx.buffer import replay
from symmgrid_mjx.envs import BatchedEnv, EnvConfig, get_task, make_env
from symmgrid_mjx.symmetry import SymmetryConfig, TransitionLayout
from symmgrid_mjx.training import checkpoint as ckpt
from symmgrid_mjx.training import metrics as mt
from symmgrid_mjx.training.config import TrainConfig, load_run_config, overrides_from_args, resolve_profile


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Static pieces of a run (hashable by identity, so it can be closed over in jit)."""

    cfg: TrainConfig
    env: Any  # envs.Env
    batched: BatchedEnv
    online_spec: replay.ReplaySpec
    demo_spec: replay.ReplaySpec
    agent_cfg: rlpd.AgentConfig
    cameras: tuple[str, ...]


class TrainState(struct.PyTreeNode):
    env: Any
    agent: rlpd.RLPDAgent
    online: replay.ReplayState
    demo: replay.ReplayState
    rng: jax.Array
    env_steps: jax.Array  # transitions collected (all worlds)
    updates: jax.Array  # critic updates done


def make_setup(cfg: TrainConfig) -> Setup:
    rec = get_task(cfg.task)
    params = rec.params
    cameras = () if cfg.state_only else params.cameras
    env_cfg = EnvConfig(task=cfg.task, image_size=cfg.image_size, cameras=cameras)
    env = make_env(env_cfg, cfg.num_worlds)
    batched = BatchedEnv(env)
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
        compute_dtype=cfg.compute_dtype, critic_actor_ratio=cfg.critic_actor_ratio,
    )
    return Setup(cfg, env, batched, online, demo, agent_cfg, tuple(cameras))


def init_state(setup: Setup, seed: int) -> TrainState:
    key = jax.random.PRNGKey(seed)
    k_env, k_agent, k_run = jax.random.split(key, 3)
    env_state = setup.batched.reset(k_env)
    agent = rlpd.RLPDAgent.create(setup.agent_cfg, env_state.obs, k_agent)
    return TrainState(
        env=env_state, agent=agent, online=replay.init(setup.online_spec), demo=replay.init(setup.demo_spec),
        rng=k_run, env_steps=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32),
    )


def _sample_updates(setup: Setup, ts: TrainState, key: jax.Array) -> dict[str, Any]:
    """(U, B) batches, each half online, half demos, symmetry applied."""
    u, b = setup.cfg.updates_per_iter, setup.cfg.batch_size
    ko, kd = jax.random.split(key)
    on = replay.sample(setup.online_spec, ts.online, ko, u * (b // 2))
    de = replay.sample(setup.demo_spec, ts.demo, kd, u * (b // 2))
    split = lambda x: x.reshape((u, b // 2) + x.shape[1:])  # noqa: E731
    return jax.tree.map(lambda x, y: jnp.concatenate([split(x), split(y)], 1), on, de)


def train_iter(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """One env step of all worlds + (if `learn`) `updates_per_iter` critic updates. Pure."""
    rng, k_act, k_env, k_samp = jax.random.split(ts.rng, 4)
    obs = ts.env.obs
    n, a_dim = setup.cfg.num_worlds, setup.agent_cfg.action_dim
    if learn:
        actions = pol.policy_apply(ts.agent, obs, k_act, deterministic=False)
    else:
        actions = jax.random.uniform(k_act, (n, a_dim), minval=-1.0, maxval=1.0)
    new = setup.batched._step(ts.env, actions, k_env)
    success = new.metrics["success"]
    transition = {
        "observations": obs, "actions": actions, "rewards": new.reward,
        "masks": 1.0 - success,  # success terminates; the time limit keeps bootstrapping
        "dones": new.done > 0, "next_observations": new.obs, "reset_pose": ts.env.info["reset_pose"],
        "valid": new.info["reset_step"] == 0,
    }
    online = replay.insert(setup.online_spec, ts.online, transition)
    ts = ts.replace(env=new, online=online, rng=rng, env_steps=ts.env_steps + n)
    info: dict[str, Any] = {"done": new.done, "success": success, "reward": new.reward}
    if learn:
        batches = _sample_updates(setup, ts, k_samp)
        agent, upd = rlpd.update(ts.agent, batches)
        ts = ts.replace(agent=agent, updates=ts.updates + setup.cfg.updates_per_iter)
        info.update({k: jnp.mean(v) for k, v in upd.items()})
    return ts, info


def train_call(setup: Setup, ts: TrainState, learn: bool) -> tuple[TrainState, dict[str, Any]]:
    """`iters_per_call` iterations under lax.scan (info stacked over iterations)."""
    return jax.lax.scan(lambda s, _: train_iter(setup, s, learn), ts, None, length=setup.cfg.iters_per_call)


def eval_round(setup: Setup, agent: rlpd.RLPDAgent, key: jax.Array, record: bool):
    """One episode per world with the deterministic policy: (success (N,), steps (N,), frames)."""
    n = setup.cfg.num_worlds
    k_reset, k_run = jax.random.split(key)
    s0 = setup.batched._reset(k_reset)
    horizon = setup.env.params.max_episode_steps

    def body(carry, k):
        s, finished, succ, length = carry
        a = pol.policy_apply(agent, s.obs, deterministic=True)
        s = setup.batched._step(s, a, k)
        ends = (s.done > 0) & ~finished
        succ = jnp.where(ends, s.metrics["success"] > 0, succ)
        length = jnp.where(finished, length, length + 1)
        finished = finished | ends
        frames = {c: s.obs[c][0] for c in setup.cameras} if record else {}
        return (s, finished, succ, length), frames

    init = (s0, jnp.zeros(n, bool), jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))
    (_, _, succ, length), frames = jax.lax.scan(body, init, jax.random.split(k_run, horizon))
    return succ, length, frames


class Trainer:
    """Compiled functions for one Setup; each is traced once (see `trace_counts`)."""

    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        self.trace_counts: collections.Counter = collections.Counter()

        def counted(name, fn):
            def wrapper(*a):
                self.trace_counts[name] += 1
                return fn(*a)
            return wrapper

        self.collect = jax.jit(counted("collect", lambda ts: train_call(setup, ts, False)), donate_argnums=0)
        self.train = jax.jit(counted("train", lambda ts: train_call(setup, ts, True)), donate_argnums=0)
        self.evaluate = jax.jit(counted("eval", lambda ag, k: eval_round(setup, ag, k, False)))
        self.evaluate_recorded = jax.jit(counted("eval_rec", lambda ag, k: eval_round(setup, ag, k, True)))
        self.insert_demos = partial(replay.insert_episodes, setup.demo_spec)


# ----------------------------------------------------------------------------------------------
# Host side: logging, plots, checkpoints.


class MetricsLog:
    """JSONL (one os.write per line, O_APPEND, flushed) + CSV rewritten atomically; a torn last
    line (a kill mid-write) is dropped when the log is reopened."""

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
        os.fsync(self.fd)
        self.rows.append(row)
        keys = sorted({k for r in self.rows for k in r})
        tmp = self.csv.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.csv)

    def close(self) -> None:
        os.close(self.fd)


def plot_curves(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = [r for r in rows if "eval_success" in r]
    tr = [r for r in rows if "train_success" in r]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, xkey, xlabel in ((axes[0], "env_steps", "env steps"), (axes[1], "wall_s", "wall-clock (s)")):
        if tr:
            ax.plot([r[xkey] for r in tr], [r["train_success"] for r in tr], label="train (running 50)", alpha=0.7)
        if ev:
            ax.plot([r[xkey] for r in ev], [r["eval_success"] for r in ev], "o-", label="eval (deterministic)")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right")
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    tmp = run_dir / ".learning_curve.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, run_dir / "learning_curve.png")


def _policy_spec(setup: Setup, obs: dict[str, Any]) -> pol.PolicySpec:
    return pol.spec_from_observation(obs, setup.agent_cfg.action_dim, setup.cfg.task, batched=True)


def evaluate(trainer: Trainer, agent, key: jax.Array, episodes: int, record: bool = False):
    """Success rate over exactly `episodes` deterministic episodes, mean length, and frames of world 0."""
    n = trainer.setup.cfg.num_worlds
    succ, lens, frames = [], [], None
    for r in range(-(-episodes // n)):
        k = jax.random.fold_in(key, r)
        if record and r == 0:
            s, ln, frames = trainer.evaluate_recorded(agent, k)
        else:
            s, ln, _ = trainer.evaluate(agent, k)
        succ.append(np.asarray(s))
        lens.append(np.asarray(ln))
    succ = np.concatenate(succ)[:episodes]
    lens = np.concatenate(lens)[:episodes]
    return float(succ.mean()), float(lens.mean()), frames


def _write_eval_gif(run_dir: Path, frames: dict[str, Any], cameras: tuple[str, ...]) -> None:
    if not frames or not cameras:
        return
    from symmgrid_mjx.render import media

    arr = {c: np.asarray(frames[c]) for c in cameras}
    clip = [media.tile([{c: arr[c][t] for c in cameras}], cameras) for t in range(len(arr[cameras[0]]))]
    media.write_gif(run_dir / "eval.gif", clip, fps=10)


def _demos(setup: Setup, run_dir: Path, seed: int, progress: bool) -> list[dict[str, Any]]:
    from symmgrid_mjx.envs import demos as dm

    path = run_dir / "demos.npz"
    if path.is_file():
        eps, _ = dm.load_demos(path)
        return eps
    cfg = setup.cfg
    n_demos = cfg.num_demos or setup.env.params.num_demos
    eps, stats = dm.collect_demos(setup.env.config, n_demos, seed=seed + 10_000, num_worlds=cfg.num_worlds,
                                  progress=progress, batched=setup.batched)
    dm.save_demos(path, eps, {"task": cfg.task, "image_size": cfg.image_size, **stats})
    return eps


def run(cfg: TrainConfig, resume: bool = False, progress: bool = True, log=print) -> dict[str, Any]:
    """Train to `cfg.env_steps`; returns a summary. Writes everything under `cfg.run_dir`."""
    from tqdm.auto import tqdm

    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / ".config.json.tmp"
    tmp.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
    os.replace(tmp, run_dir / "config.json")
    t_start = time.perf_counter()
    setup = make_setup(cfg)
    trainer = Trainer(setup)
    ts = init_state(setup, cfg.seed)
    spec = _policy_spec(setup, jax.device_get(ts.env.obs))
    wall_offset = 0.0
    if resume:
        if ckpt.latest_checkpoint(run_dir) is None:
            raise ValueError(f"--resume {str(run_dir)!r} has no checkpoint yet; allowed: a run dir with one")
        target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
        restored, meta = ckpt.restore_checkpoint(run_dir, target)
        ts = ts.replace(**restored)
        wall_offset = float(meta["metadata"].get("wall_s", 0.0))
        log(f"resumed from step {int(ts.env_steps)} (buffers refill from scratch; see README)")
    eps = _demos(setup, run_dir, cfg.seed, progress)
    ts = ts.replace(demo=trainer.insert_demos(ts.demo, eps))
    log_file = MetricsLog(run_dir)
    recent = mt.RunningMean(50)
    per_call = cfg.num_worlds * cfg.iters_per_call
    next_eval = int(ts.env_steps)
    next_ckpt = int(ts.env_steps) + cfg.checkpoint_every
    summary: dict[str, Any] = {}
    bar = tqdm(total=cfg.env_steps, initial=int(ts.env_steps), disable=not progress, desc="env steps",
               unit="step")
    eval_key = jax.random.PRNGKey(cfg.seed + 1)
    episodes = 0
    try:
        while True:
            steps = int(ts.env_steps)
            if steps >= next_eval or steps >= cfg.env_steps:
                record = steps >= cfg.env_steps or steps == 0
                sr, ln, frames = evaluate(trainer, ts.agent, jax.random.fold_in(eval_key, steps),
                                          cfg.eval_episodes, record)
                wall = time.perf_counter() - t_start + wall_offset
                row = {"env_steps": steps, "updates": int(ts.updates), "wall_s": wall,
                       "robot_minutes": steps / 10.0 / 60.0, "eval_success": sr, "eval_episode_len": ln,
                       "eval_episodes": cfg.eval_episodes}
                log_file.write(row)
                plot_curves(run_dir, log_file.rows)
                if record:
                    _write_eval_gif(run_dir, frames, setup.cameras)
                bar.set_postfix(eval=f"{sr:.2f}", train=f"{recent.value:.2f}")
                log(f"eval @ {steps} env steps, {wall:.0f} s: success {sr:.2f} over {cfg.eval_episodes} episodes")
                summary = {"env_steps": steps, "eval_success": sr, "wall_s": wall}
                next_eval = steps + cfg.eval_every
                if steps >= cfg.env_steps:
                    break
            learn = int(replay.size(setup.online_spec, ts.online)) >= cfg.learning_starts
            ts, info = (trainer.train if learn else trainer.collect)(ts)
            info = jax.device_get(info)
            done, succ = np.asarray(info["done"]), np.asarray(info["success"])
            for t in range(done.shape[0]):
                ended = done[t] > 0
                if ended.any():
                    recent.add(*succ[t][ended].tolist())
                    episodes += int(ended.sum())
            wall = time.perf_counter() - t_start + wall_offset
            row = {"env_steps": int(ts.env_steps), "updates": int(ts.updates), "wall_s": wall,
                   "robot_minutes": int(ts.env_steps) / 10.0 / 60.0, "episodes": episodes,
                   "train_success": recent.value if len(recent) else 0.0}
            row.update({k: float(np.mean(v)) for k, v in info.items() if k not in ("done", "success", "reward")})
            log_file.write(row)
            bar.update(per_call)
            if int(ts.env_steps) >= next_ckpt:
                _save(run_dir, ts, spec, wall, cfg)
                next_ckpt += cfg.checkpoint_every
    finally:
        bar.close()
        log_file.close()
    _save(run_dir, ts, spec, summary.get("wall_s", 0.0), cfg)
    summary.update(run_dir=str(run_dir), trace_counts=dict(trainer.trace_counts),
                   setup_s=None, episodes=episodes, train_success=recent.value if len(recent) else 0.0)
    return summary


def _save(run_dir: Path, ts: TrainState, spec: pol.PolicySpec, wall: float, cfg: TrainConfig) -> None:
    state = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
    ckpt.save_checkpoint(run_dir, int(ts.env_steps), state, policy=ts.agent.policy_params(), spec=spec,
                         metadata={"wall_s": wall, "task": cfg.task, "K": cfg.K, "width": cfg.width})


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
        if "run_dir" not in over:
            cfg = dataclasses.replace(cfg, run_dir=f"runs/{cfg.task}_K{cfg.K}_W{cfg.width:g}_s{cfg.seed}")
        print(f"profile: {cfg.resolved_profile} (backend {platform}): {cfg.num_worlds} worlds, "
              f"{cfg.image_size}^2 images, batch {cfg.batch_size}, {cfg.updates_per_iter} critic updates per "
              f"step of all worlds, {cfg.env_steps} env steps, eval {cfg.eval_episodes} episodes every "
              f"{cfg.eval_every}; run dir {cfg.run_dir}", flush=True)
    summary = run(cfg, resume=bool(args.resume))
    print(json.dumps({k: v for k, v in summary.items() if k != "trace_counts"}), flush=True)
