"""The host loop of a training run: demos, the collect/train calls, evaluation, checkpoints and resume.

`run(cfg, progress_fn=...)` drives `training.programs.Trainer` to `cfg.run.env_steps` per seed and reports
every call and every evaluation to `progress_fn` (a `training.logs.Progress`), as brax's trainers do;
what is written, plotted or printed is the caller's business (`training.logs.RunLogger` for the CLI).
It owns the run directory's state: `config.json` (written once setup has succeeded), `demos.npz` and
`checkpoints/` (orbax; training state, the deployable policy, and the host counters, so `--resume`
continues the episode count and the running training success).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx import checkpoint as ckpt
from symmgrid_mjx import policy as pol
from symmgrid_mjx.buffer import replay
from symmgrid_mjx.envs import demos as dm
from symmgrid_mjx.robot import serl
from symmgrid_mjx.training import metrics as mt
from symmgrid_mjx.training.config import TrainConfig
from symmgrid_mjx.training.logs import Progress, ProgressFn
from symmgrid_mjx.training.programs import Trainer, make_setup, online_capacities, rows_of

TRAIN_WINDOW = 50  # episodes in the running training success
# What a trainer compiled for one config can be reused for: these fields change no program.
SCHEDULE_FIELDS = ("run.run_dir", "run.env_steps", "run.eval_every", "run.eval_episodes", "run.checkpoint_every",
                   "run.runs")  # K, W and seed are data; the row count is num_seeds


def evaluate(trainer: Trainer, agents: Any, key: jax.Array, episodes: int, record: bool = False,
             cfg: TrainConfig | None = None):
    """Per run, the means over exactly `episodes` deterministic episodes of `eval_round`'s stats
    ({name: (S,)}: success rate, episode length, final goal distance (m) and angle (rad), the share of episodes
    that reached each of the task's `PEAK_METRICS`), and the frames of run 0, world 0 when `record`. The
    episodes' starts depend on the run's seed alone, so runs that share a seed are evaluated on the same
    starts. With P > 1 policies (a reset-free task's directions) each policy is evaluated on `episodes`
    episodes from its own tray: `{name}_{direction}` per policy (`serl.DIRECTIONS`), and `{name}` their mean;
    the frames are policy 0's."""
    seeds = jnp.asarray([sd for _, _, sd in (cfg or trainer.setup.cfg).rows()], jnp.uint32)
    frames, per_policy = None, []
    for p in range(trainer.setup.policies):
        parts: list[dict[str, np.ndarray]] = []
        for r in range(-(-episodes // trainer.setup.eval_worlds)):
            round_key = jax.random.fold_in(jax.random.fold_in(key, p) if p else key, r)
            keys = jax.vmap(lambda sd, k=round_key: jax.random.fold_in(k, sd))(seeds)
            stats, fr = trainer.eval_call(agents, keys, p)
            if record and r == 0 and p == 0:
                frames = jax.tree.map(lambda x: np.asarray(x[0]), fr)
            parts.append({k: np.asarray(v) for k, v in stats.items()})
        per_policy.append({k: np.concatenate([x[k] for x in parts], 1)[:, :episodes].mean(1) for k in parts[0]})
    if len(per_policy) == 1:
        return per_policy[0], frames
    means = {k: np.mean([m[k] for m in per_policy], 0) for k in per_policy[0]}
    for name, m in zip(serl.DIRECTIONS, per_policy, strict=False):
        means.update({f"{k}_{name}": v for k, v in m.items()})
    return means, frames


def _strip_schedule(cfg: TrainConfig) -> dict[str, Any]:
    d = cfg.to_dict()
    for path in SCHEDULE_FIELDS:
        section, name = path.split(".")
        d[section].pop(name)
    return d


def _demos(trainer: Trainer, run_dir: Path) -> tuple[list[dict[str, Any]], list[int] | None]:
    """The run's demo episodes (collected by the expert and saved the first time) and each one's direction
    (`task_ids`, a task with trays) or None."""
    path = run_dir / "demos.npz"
    if path.is_file():
        eps, meta = dm.load_demos(path)
        return eps, meta.get("task_ids")
    cfg = trainer.setup.cfg
    rollout = trainer.demo_call if trainer.demo_rollout is not None else None
    eps, stats = dm.collect_demos(cfg.env, trainer.num_demos, seed=cfg.run.seed + 10_000,
                                  num_worlds=cfg.run.num_worlds, progress=False, rollout=rollout)
    dm.save_demos(path, eps, {"task": cfg.task, "image_size": cfg.env.image_size, **stats})
    return eps, stats.get("task_ids")


def _seed_slice(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def _updates(ts: Any, i: int, p: int) -> int:
    """Critic updates of run i: per policy, the most any of its P policies did (each updates on its own)."""
    return int(np.max(np.asarray(ts.updates[i * p:(i + 1) * p])))


def _write_config(run_dir: Path, cfg: TrainConfig) -> None:
    tmp = run_dir / ".config.json.tmp"
    tmp.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
    os.replace(tmp, run_dir / "config.json")


def holds_run(run_dir: str | Path) -> bool:
    return any((Path(run_dir) / f).exists() for f in ("config.json", "metrics.jsonl", ckpt.CKPT_DIR))


def run(cfg: TrainConfig, *, resume: bool = False, progress_fn: ProgressFn | None = None,
        trainer: Trainer | None = None) -> dict[str, Any]:
    """Train every seed to `cfg.run.env_steps`; returns a summary. Writes the run's state under
    `cfg.run.run_dir` and reports progress to `progress_fn`.

    `trainer`: reuse the compiled programs of an earlier run whose config differs at most in
    `SCHEDULE_FIELDS` (sweeps and tests: no recompilation)."""
    report = progress_fn or (lambda p: None)
    r = cfg.run
    run_dir = Path(r.run_dir)
    if not resume and holds_run(run_dir):
        raise ValueError(f"--run-dir {str(run_dir)!r} is invalid: it already holds a run; allowed: a new directory, "
                         f"or --resume {str(run_dir)!r} to continue that run")
    t_start = time.perf_counter()
    if trainer is None:
        trainer = Trainer(make_setup(cfg))
    elif _strip_schedule(trainer.setup.cfg) != _strip_schedule(cfg):
        raise ValueError("trainer was compiled for a different config; allowed: differences in "
                         + ", ".join(SCHEDULE_FIELDS))

    setup = trainer.setup
    P = setup.policies  # noqa: N806 - the docs' name for the policies per run
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_config(run_dir, cfg)  # setup succeeded: from here on the directory holds this run
    if setup.encoder_dir:  # which pretrained encoder the agents started from, and how well it reads the state
        shutil.copyfile(Path(setup.encoder_dir) / "encoder.json", run_dir / "encoder.json")
    startup: dict[str, float] = {}

    def lap(name: str) -> None:
        startup[name] = time.perf_counter() - t_start - sum(startup.values())

    lap("setup_s")
    need_demos = not (run_dir / "demos.npz").is_file()
    if len(trainer.devices) == 1:
        trainer.precompile(demos=need_demos)  # traced against init's abstract output: every compile starts now
        lap("trace_s")
    ts = trainer.initial_state(rows=rows_of(cfg))
    jax.block_until_ready(ts.env_steps)
    lap("init_s")
    if len(trainer.devices) > 1:
        trainer.precompile(ts, demos=need_demos)
        lap("trace_s")
    spec = pol.spec_from_observation(jax.device_get(ts.env.obs), setup.agent_cfg.network.action_dim, cfg.task,
                                     batched=True)
    rows_kws = [dict(seed=sd) if not r.runs else dict(run=i, K=k, width=w, seed=sd)
                for i, (k, w, sd) in enumerate(cfg.rows())]
    seeds = [sd for _, _, sd in cfg.rows()]
    host = {"wall_s": 0.0, "episodes": [0] * len(seeds), "recent": [[] for _ in seeds],
            "false_positives": [0] * len(seeds), "recent_policy": [[[] for _ in range(P)] for _ in seeds]}
    if resume:
        if ckpt.latest_checkpoint(run_dir) is None:
            raise ValueError(f"--resume {str(run_dir)!r} is invalid: it has no checkpoint yet; allowed: a run "
                             "directory with one")
        target = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
        restored, meta = ckpt.restore_checkpoint(run_dir, target)
        ts = ts.replace(**restored)
        host.update({k: meta["metadata"][k] for k in host if k in meta["metadata"]})
    per_call = cfg.env_steps_per_call()  # what this call inserts must fit a reused trainer's allocation
    to_insert = -(-(r.env_steps - int(ts.env_steps[0])) // per_call) * per_call
    if setup.online_spec.capacity < min(max(online_capacities(cfg)), to_insert):
        raise ValueError(f"the trainer's online buffer ({setup.online_spec.capacity} transitions, sized for a shorter "
                         f"run) is too small for env_steps={r.env_steps}; allowed: a trainer compiled for at least as "
                         "many env steps")
    recent = [mt.RunningMean(TRAIN_WINDOW, values) for values in host["recent"]]
    recent_policy = [[mt.RunningMean(TRAIN_WINDOW, v) for v in run] for run in host["recent_policy"]]  # P > 1 only
    episodes = list(host["episodes"])
    false_positives = list(host["false_positives"])  # steps the reward called a success the privileged one denies
    random_phase = [0, 0]  # (successes, episodes) while acting uniformly at random (before learning starts)
    steps = int(ts.env_steps[0])
    next_eval, next_ckpt = steps, steps + r.checkpoint_every
    wall_offset = float(host["wall_s"])
    summary: dict[str, Any] = {}
    eval_key = jax.random.PRNGKey(r.seed + 1)
    wall = wall_offset
    learn = have_demos = False
    clock = {"eval_s": 0.0, "collect_s": 0.0, "train_s": 0.0}  # seconds in the jitted calls, compiles included

    def save() -> None:
        state = {"agent": ts.agent, "rng": ts.rng, "env_steps": ts.env_steps, "updates": ts.updates}
        meta = {"wall_s": wall, "task": cfg.task, "K": cfg.symmetry.K, "width": cfg.symmetry.width, "seeds": seeds,
                "runs": [list(x) for x in cfg.rows()], "episodes": episodes, "recent": [rm.values for rm in recent],
                "false_positives": false_positives,
                "recent_policy": [[rm.values for rm in run] for run in recent_policy]}
        # Run 0's policies: policy 0 is the checkpoint's policy; a reset-free task's others by direction name.
        others = {serl.DIRECTIONS[p]: _seed_slice(ts.agent, p).policy_params() for p in range(1, P)}
        ckpt.save_checkpoint(run_dir, int(ts.env_steps[0]), state, policy=_seed_slice(ts.agent, 0).policy_params(),
                             policies=others, spec=spec, metadata=meta)

    while True:
        steps = int(ts.env_steps[0])
        if steps >= next_eval or steps >= r.env_steps:
            record = steps >= r.env_steps or steps == 0
            t0 = time.perf_counter()
            ev, frames = evaluate(trainer, ts.agent, jax.random.fold_in(eval_key, steps), r.eval_episodes, record, cfg)
            clock["eval_s"] += time.perf_counter() - t0
            wall = time.perf_counter() - t_start + wall_offset
            if "first_eval_s" not in startup:
                startup["first_eval_s"] = time.perf_counter() - t0
                report(Progress("startup", steps, [], info=dict(startup)))
            rows = [{**rows_kws[i], "env_steps": steps, "updates": _updates(ts, i, P), "episodes": episodes[i],
                     "wall_s": wall, "robot_minutes": steps / 10.0 / 60.0,
                     **{f"eval_{k}": float(v[i]) for k, v in ev.items()}, "eval_episodes": r.eval_episodes, **clock}
                    for i in range(len(seeds))]
            report(Progress("eval", steps, rows, frames=frames if record else None))
            sr = ev["success"]
            summary = {"env_steps": steps, "eval_success": float(sr.mean()),
                       "eval_success_per_seed": [float(x) for x in sr],
                       "eval_goal_distance": float(ev["goal_distance"].mean()),
                       "eval_goal_angle": float(ev["goal_angle"].mean()), "wall_s": wall}
            next_eval = steps + r.eval_every
            if steps >= r.env_steps:
                break
        if not have_demos:  # after the untrained policy's evaluation, so that comes without waiting for them
            t0 = time.perf_counter()
            eps, task_ids = _demos(trainer, run_dir)
            ts = ts.replace(demo=trainer.insert_demos(ts.demo, eps, task_ids if P > 1 else None))  # every run's
            startup["demos_s"] = time.perf_counter() - t0
            have_demos = True
        # Sizes only (a slice of the whole buffer would copy its frames); once learning, always.
        learn = learn or int(jax.vmap(partial(replay.size, setup.online_spec))(ts.online)[0]) >= r.learning_starts
        t0 = time.perf_counter()
        ts, info = trainer.step(ts, learn)
        info = jax.device_get(info)
        clock["train_s" if learn else "collect_s"] += time.perf_counter() - t0
        wall = time.perf_counter() - t_start + wall_offset
        rows = []
        for i in range(len(seeds)):
            done, succ = np.asarray(info["done"][i]), np.asarray(info["success"][i])
            false_positives[i] += int(np.asarray(info["false_positive"][i]).sum())
            ended = done > 0
            if ended.any():
                recent[i].add(*succ[ended].tolist())
                episodes[i] += int(ended.sum())
                if P > 1:  # in time order within each policy's episodes
                    owner = np.asarray(info["policy"][i])
                    for p in range(P):
                        recent_policy[i][p].add(*succ[ended & (owner == p)].tolist())
                if not learn:
                    random_phase[0] += int((succ[ended] > 0).sum())
                    random_phase[1] += int(ended.sum())
            row = {**rows_kws[i], "env_steps": int(ts.env_steps[i]), "updates": _updates(ts, i, P), "wall_s": wall,
                   "robot_minutes": int(ts.env_steps[i]) / 10.0 / 60.0, "episodes": episodes[i],
                   "train_success": recent[i].value if len(recent[i]) else 0.0,
                   "false_positives": false_positives[i]}
            if P > 1:
                row.update({f"train_success_{serl.DIRECTIONS[p]}": rm.value if len(rm) else 0.0
                            for p, rm in enumerate(recent_policy[i])})
                row.update({f"updates_{serl.DIRECTIONS[p]}": int(ts.updates[i * P + p]) for p in range(P)})
            row.update({k: float(np.mean(v[i])) for k, v in info.items()
                        if k not in ("done", "success", "false_positive", "policy")})
            rows.append(row)
        report(Progress("train", int(ts.env_steps[0]), rows))
        if int(ts.env_steps[0]) >= next_ckpt:
            save()
            next_ckpt += r.checkpoint_every
    save()
    summary.update(startup=startup, run_dir=str(run_dir), trace_counts=dict(trainer.trace_counts), episodes=episodes,
                   clock=clock, false_positives=false_positives,
                   train_success=[rm.value if len(rm) else 0.0 for rm in recent],
                   random_policy_success=random_phase[0] / random_phase[1] if random_phase[1] else None,
                   random_policy_episodes=random_phase[1])
    return summary

