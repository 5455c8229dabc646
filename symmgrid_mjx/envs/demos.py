"""Scripted demonstrations: collect with the privileged expert in batched worlds, save, load.

Owns the demo file format (versioned `.npz`, written atomically: a killed run leaves no half file)
and its loader, which returns episodes in exactly the layout `buffer.insert_episodes` consumes.
Collection is `expert_rollout`: one expert episode per world, the whole episode in one jitted call on
the device (a while_loop of `BatchedEnv.step_worlds` and the vmapped expert); the host only slices the
successful episodes out of the returned arrays.

File layout (format "symmgrid_mjx.demos", version 1): per camera `frames/<cam>` (sum_i (T_i + 1), H,
W, 3) uint8 with each episode's T_i + 1 observation frames stored once; `state` (sum_i (T_i + 1), 19);
`actions` (sum T_i, A); `rewards`, `masks`, `dones` (sum T_i,); `reset_pose` (episodes, 7);
`lengths` (episodes,); `meta` (JSON: format, version, task, cameras, image_size, seed, ...; for a task with
trays, `task_ids`: each episode's direction).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx.envs.base import BatchedEnv, EnvConfig
from symmgrid_mjx.envs.registry import get_task, make_env
from symmgrid_mjx.fileio import atomic_write_npz

FORMAT = "symmgrid_mjx.demos"
VERSION = 1
Episode = dict[str, Any]


def expert_rollout(
    batched: BatchedEnv, key: jax.Array, noise: float = 0.05, record: int | None = None
) -> dict[str, Any]:
    """Pure and jittable: one expert episode in every world of `batched`, from a fresh reset, on the device.

    A `while_loop` over at most `max_episode_steps` steps that stops once every world's episode has ended
    (the delayed auto-reset restarts a world after its end; those steps are never read). Returns, with
    T = max_episode_steps and N = `record` worlds (the first ones; default all): `obs` {key: (T + 1, N, ...)}
    (index 0 the reset observation, t + 1 the one after step t), `actions` (T, N, A), `rewards`, `dones`,
    `success` (T, N; the privileged success), `terminated` (T, N; an end by the reward's success, not the time
    limit: the same unless `batched` has an image reward), `ends` (N,) the step index at which each world's
    episode ended, and `reset_pose` (N, 7). A task with trays (relocation) starts world w on tray
    `w % num_trays`, forward and backward alike, and also returns `task_id` (N,). All worlds are stepped;
    `record` only bounds the buffers (a big eval env at 128^2 would otherwise hold GBs of frames)."""
    rec = get_task(batched.env.config.task)
    horizon, n_all = rec.params.max_episode_steps, batched.num_worlds
    n = n_all if record is None else max(1, min(int(record), n_all))
    k0, k_steps = jax.random.split(key)
    step_keys = jax.random.split(k_steps, (horizon, 2))
    trays = jnp.arange(n_all) % rec.params.num_trays if rec.params.num_trays else None
    s0 = batched.reset_worlds(jax.random.split(k0, n_all), trays)
    expert = jax.vmap(lambda info, k: rec.expert(info, k, noise))
    a_dim = batched.env.action_size
    buf = {
        "obs": {k: jnp.zeros((horizon + 1, n) + v.shape[1:], v.dtype).at[0].set(v[:n]) for k, v in s0.obs.items()},
        "actions": jnp.zeros((horizon, n, a_dim), jnp.float32),
        "rewards": jnp.zeros((horizon, n), jnp.float32),
        "dones": jnp.zeros((horizon, n), bool),
        "success": jnp.zeros((horizon, n), bool),
        "terminated": jnp.zeros((horizon, n), bool),
    }

    def cond(carry):
        t, _, ended, _, _ = carry
        return (t < horizon) & ~jnp.all(ended)

    def body(carry):
        t, st, ended, ends, b = carry
        a = expert(st.info, jax.random.split(step_keys[t, 0], n_all))
        st = batched.step_worlds(st, a, jax.random.split(step_keys[t, 1], n_all))
        done = (st.done > 0)[:n]
        b = {"obs": {k: b["obs"][k].at[t + 1].set(v[:n]) for k, v in st.obs.items()},
             "actions": b["actions"].at[t].set(a[:n].astype(jnp.float32)),
             "rewards": b["rewards"].at[t].set(st.reward[:n].astype(jnp.float32)),
             "dones": b["dones"].at[t].set(done),
             "success": b["success"].at[t].set(st.metrics["success"][:n] > 0),
             "terminated": b["terminated"].at[t].set(done & (st.info["truncation"][:n] == 0))}
        ends = jnp.where(done & ~ended, t, ends)
        return t + 1, st, ended | done, ends, b

    init = (jnp.zeros((), jnp.int32), s0, jnp.zeros(n, bool), jnp.full(n, horizon - 1, jnp.int32), buf)
    _, _, _, ends, b = jax.lax.while_loop(cond, body, init)
    out = {**b, "ends": ends, "reset_pose": s0.info["reset_pose"][:n]}
    return out if trays is None else {**out, "task_id": trays[:n]}


def rollout_episodes(rollout: dict[str, Any]) -> tuple[list[Episode], list[bool]]:
    """Host side of `expert_rollout`: every world's episode (world order) and whether it succeeded."""
    r = jax.device_get(rollout)
    eps, succ = [], []
    for w, e in enumerate(np.asarray(r["ends"]).tolist()):
        frames = {k: np.asarray(v[: e + 2, w]) for k, v in r["obs"].items()}
        t = e + 1
        eps.append({
            "observations": {k: v[:-1] for k, v in frames.items()},
            "next_observations": {k: v[1:] for k, v in frames.items()},
            "actions": np.asarray(r["actions"][:t, w], np.float32),
            "rewards": np.asarray(r["rewards"][:t, w], np.float32),
            "masks": np.where(r["terminated"][:t, w], 0.0, 1.0).astype(np.float32),  # time-limit ends bootstrap
            "dones": np.asarray(r["dones"][:t, w], bool),
            "reset_pose": np.tile(np.asarray(r["reset_pose"][w], np.float32), (t, 1)),
        })
        succ.append(bool(r["success"][e, w]))
    return eps, succ


def collect_demos(
    config: EnvConfig,
    num_episodes: int | None = None,
    seed: int = 0,
    num_worlds: int = 8,
    noise: float = 0.05,
    max_rounds: int | None = None,
    progress: bool = True,
    batched: BatchedEnv | None = None,
    rollout: Callable[[jax.Array], dict[str, Any]] | None = None,
) -> tuple[list[Episode], dict[str, Any]]:
    """Successful expert episodes (observations, actions, rewards, masks, dones, next_observations,
    reset_pose; leaves with a leading time axis) and collection stats.

    Rounds of `expert_rollout` (one episode per world, all on the device, one call per round) until
    `num_episodes` have succeeded; the first successes in (round, world) order are kept. A task with trays
    (relocation) collects `num_episodes` per tray, i.e. per direction (default `num_demos` each: the SymmGrid
    authors' record_demo.py:59 records 30 forward and 30 backward), and `stats["task_ids"]` gives each kept
    episode's. `batched`: reuse a built env (its worlds and config win over `num_worlds`/`config`);
    `rollout`: an already compiled `key -> expert_rollout(batched, key, noise)` (the trainer's, compiled in
    the background). `max_rounds` (default: enough for 4x the episodes needed, and at least 20) bounds the
    rounds before a RuntimeError."""
    rec = get_task(config.task)
    n_eps = rec.params.num_demos if num_episodes is None else num_episodes
    if not isinstance(n_eps, int) or n_eps < 1:
        raise ValueError(f"num_episodes={num_episodes!r} is invalid; allowed: a positive integer")
    if rollout is None:
        be = batched if batched is not None else BatchedEnv(make_env(config, num_worlds))
        rollout = jax.jit(lambda k: expert_rollout(be, k, noise))
    groups = max(rec.params.num_trays, 1)
    done_eps: list[Episode] = []
    task_ids: list[int] = []
    attempts = successes = steps = rounds = 0
    need, limit = n_eps * groups, max_rounds
    bar = _bar(need, progress, "demos")
    while len(done_eps) < need and (limit is None or rounds < limit):
        r = rollout(jax.random.fold_in(jax.random.PRNGKey(seed), rounds))
        eps, succ = rollout_episodes(r)
        ids = np.asarray(r["task_id"]).tolist() if "task_id" in r else [0] * len(eps)
        rounds += 1
        if limit is None:  # the worlds per round are known once one has run
            limit = max(20, -(-4 * need // len(eps)))
        attempts += len(eps)
        successes += sum(succ)
        steps += max(len(e["actions"]) for e in eps)
        for e, ok, k in zip(eps, succ, ids, strict=True):
            if ok and task_ids.count(k) < n_eps:
                done_eps.append(e)
                task_ids.append(k)
                bar.update(1)
    bar.close()
    if len(done_eps) < need:
        per = f" per tray ({[task_ids.count(k) for k in range(groups)]})" if groups > 1 else ""
        raise RuntimeError(f"expert produced {len(done_eps)} of {need} successful demos{per} in {rounds} "
                           f"rounds of {len(eps)} episodes")
    stats = {"attempts": attempts, "successes": successes, "env_steps": steps, "rounds": rounds,
             "num_worlds": len(eps)}
    return done_eps, (stats if groups == 1 else {**stats, "task_ids": task_ids})


def save_demos(path: str | os.PathLike, episodes: list[Episode], meta: dict[str, Any]) -> Path:
    """Write the versioned demo file atomically (temp file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cams = sorted(k for k in episodes[0]["observations"] if k != "state")
    arrays: dict[str, np.ndarray] = {
        "state": np.concatenate([np.concatenate([e["observations"]["state"], e["next_observations"]["state"][-1:]])
                                 for e in episodes]).astype(np.float32),
        "actions": np.concatenate([e["actions"] for e in episodes]).astype(np.float32),
        "rewards": np.concatenate([e["rewards"] for e in episodes]).astype(np.float32),
        "masks": np.concatenate([e["masks"] for e in episodes]).astype(np.float32),
        "dones": np.concatenate([e["dones"] for e in episodes]).astype(bool),
        "reset_pose": np.stack([e["reset_pose"][0] for e in episodes]).astype(np.float32),
        "lengths": np.asarray([len(e["actions"]) for e in episodes], np.int64),
    }
    for c in cams:
        arrays[f"frames/{c}"] = np.concatenate(
            [np.concatenate([e["observations"][c], e["next_observations"][c][-1:]]) for e in episodes]
        ).astype(np.uint8)
    full_meta = {"format": FORMAT, "version": VERSION, "cameras": cams, **meta}
    arrays["meta"] = np.frombuffer(json.dumps(full_meta).encode(), np.uint8)
    return atomic_write_npz(path, arrays)


def load_demos(path: str | os.PathLike) -> tuple[list[Episode], dict[str, Any]]:
    """Episodes in `buffer.insert_episodes` layout, and the file's metadata. Checks format/version."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"demo file {str(path)!r} not found")
    with np.load(path) as z:
        if "meta" not in z:
            raise ValueError(f"{str(path)!r} is not a symmgrid_mjx demo file (no meta)")
        meta = json.loads(bytes(z["meta"]).decode())
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise ValueError(f"{str(path)!r} has format {meta.get('format')!r} v{meta.get('version')}; "
                             f"allowed: {FORMAT!r} v{VERSION}")
        data = {k: z[k] for k in z.files if k != "meta"}
    eps: list[Episode] = []
    o = f = 0
    for i, t in enumerate(data["lengths"].tolist()):
        frames = {"state": data["state"][f : f + t + 1]}
        for c in meta["cameras"]:
            frames[c] = data[f"frames/{c}"][f : f + t + 1]
        eps.append({
            "observations": {k: v[:-1] for k, v in frames.items()},
            "next_observations": {k: v[1:] for k, v in frames.items()},
            "actions": data["actions"][o : o + t],
            "rewards": data["rewards"][o : o + t],
            "masks": data["masks"][o : o + t],
            "dones": data["dones"][o : o + t],
            "reset_pose": np.tile(data["reset_pose"][i], (t, 1)),
        })
        o += t
        f += t + 1
    return eps, meta


def _bar(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, leave=False)

