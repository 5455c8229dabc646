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

`Trainer` jits these vmapped over a leading seed axis (`num_seeds`, 1 by default): seeds train
together in one XLA program and one compile. The host loop (`run`) does demos, evaluation scheduling,
logging (JSONL + CSV, one row per seed, flushed per line), learning-curve PNGs, eval GIFs and orbax
checkpoints, with `--resume`.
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
    env = make_env(env_cfg, cfg.num_worlds, num_replicas=cfg.num_seeds)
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


def init_state(setup: Setup, seed: int | jax.Array) -> TrainState:
    """One seed's initial state (pure; vmap it over seeds, see `Trainer.init`)."""
    key = jax.random.PRNGKey(seed)
    k_env, k_agent, k_run = jax.random.split(key, 3)
    env_state = setup.batched._reset(k_env)
    agent = rlpd._create(setup.agent_cfg, rlpd._select_obs(env_state.obs, setup.agent_cfg), k_agent)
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
    """`iters_per_call` iterations under lax.scan (info stacked over iterations). On CPU the scan is
    unrolled: XLA:CPU runs conv weight gradients ~20x slower inside a loop (see agents.rlpd)."""
    n = setup.cfg.iters_per_call
    unroll = n if jax.default_backend() == "cpu" else 1
    return jax.lax.scan(lambda s, _: train_iter(setup, s, learn), ts, None, length=n, unroll=unroll)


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
        frames = {c: s.obs[c][0] for c in setup.cameras} if record else {}  # world 0 only: cheap
        return (s, finished, succ, length), frames

    init = (s0, jnp.zeros(n, bool), jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))
    (_, _, succ, length), frames = jax.lax.scan(body, init, jax.random.split(k_run, horizon))
    return succ, length, frames


class Trainer:
    """Compiled functions for one Setup, vmapped over a leading seed axis; each traces once."""

    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        self.trace_counts: collections.Counter = collections.Counter()

        def counted(name, fn):
            def wrapper(*a):
                self.trace_counts[name] += 1
                return fn(*a)
            return wrapper

        v = jax.vmap
        self.init = jax.jit(counted("init", v(lambda seed: init_state(setup, seed))))
        self.collect = jax.jit(counted("collect", v(lambda ts: train_call(setup, ts, False))), donate_argnums=0)
        self.train = jax.jit(counted("train", v(lambda ts: train_call(setup, ts, True))), donate_argnums=0)
        self.evaluate = jax.jit(counted("eval", v(lambda ag, k: eval_round(setup, ag, k, True))))
        self.insert_demos = partial(replay.insert_episodes, setup.demo_spec)

    def initial_state(self) -> TrainState:
        cfg = self.setup.cfg
        return self.init(jnp.arange(cfg.seed, cfg.seed + cfg.num_seeds))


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

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    seeds = sorted({r.get("seed", 0) for r in rows})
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
    """Per seed: success rate over exactly `episodes` deterministic episodes and mean length (S,);
    frames of seed 0, world 0 when `record`."""
    cfg = trainer.setup.cfg
    succ, lens, frames = [], [], None
    for r in range(-(-episodes // cfg.num_worlds)):
        keys = jax.random.split(jax.random.fold_in(key, r), cfg.num_seeds)
        s, ln, fr = trainer.evaluate(agents, keys)
        if record and r == 0:
            frames = jax.tree.map(lambda x: np.asarray(x[0]), fr)
        succ.append(np.asarray(s))
        lens.append(np.asarray(ln))
    succ = np.concatenate(succ, 1)[:, :episodes]
    lens = np.concatenate(lens, 1)[:, :episodes]
    return succ.mean(1), lens.mean(1), frames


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
    # The run's env renders num_seeds x num_worlds worlds at once; single-seed runs can reuse it.
    batched = setup.batched if cfg.num_seeds == 1 else None
    eps, stats = dm.collect_demos(setup.env.config, n_demos, seed=seed + 10_000, num_worlds=cfg.num_worlds,
                                  progress=progress, batched=batched)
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
    ts = trainer.initial_state()
    spec = _policy_spec(setup, _seed_slice(jax.device_get(ts.env.obs), 0))
    wall_offset = 0.0
    if resume:
        if ckpt.latest_checkpoint(run_dir) is None:
            raise ValueError(f"--resume {str(run_dir)!r} has no checkpoint yet; allowed: a run dir with one")
        target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
        restored, meta = ckpt.restore_checkpoint(run_dir, target)
        ts = ts.replace(**restored)
        wall_offset = float(meta["metadata"].get("wall_s", 0.0))
        log(f"resumed from step {int(ts.env_steps[0])} (buffers refill from scratch; see README)")
    eps = _demos(setup, run_dir, cfg.seed, progress)
    demo = trainer.insert_demos(_seed_slice(ts.demo, 0), eps)  # the same demos for every seed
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
    try:
        while True:
            steps = int(ts.env_steps[0])
            if steps >= next_eval or steps >= cfg.env_steps:
                record = steps >= cfg.env_steps or steps == 0
                sr, ln, frames = evaluate(trainer, ts.agent, jax.random.fold_in(eval_key, steps),
                                          cfg.eval_episodes, record)
                wall = time.perf_counter() - t_start + wall_offset
                for i, sd in enumerate(seeds):
                    log_file.write({"seed": sd, "env_steps": steps, "updates": int(ts.updates[i]), "wall_s": wall,
                                    "robot_minutes": steps / 10.0 / 60.0, "eval_success": float(sr[i]),
                                    "eval_episode_len": float(ln[i]), "eval_episodes": cfg.eval_episodes})
                plot_curves(run_dir, log_file.rows)
                if record:
                    _write_eval_gif(run_dir, frames, setup.cameras)
                bar.set_postfix(eval=f"{sr.mean():.2f}", train=f"{np.nanmean([r.value for r in recent]):.2f}")
                log(f"eval @ {steps} env steps, {wall:.0f} s: success {np.round(sr, 2).tolist()} "
                    f"({cfg.eval_episodes} episodes per seed)")
                summary = {"env_steps": steps, "eval_success": float(sr.mean()),
                           "eval_success_per_seed": [float(x) for x in sr], "wall_s": wall}
                next_eval = steps + cfg.eval_every
                if steps >= cfg.env_steps:
                    break
            learn = int(replay.size(setup.online_spec, _seed_slice(ts.online, 0))) >= cfg.learning_starts
            ts, info = (trainer.train if learn else trainer.collect)(ts)
            info = jax.device_get(info)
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
    summary.update(run_dir=str(run_dir), trace_counts=dict(trainer.trace_counts), episodes=episodes,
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
