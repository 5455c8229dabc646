"""Scripted demonstrations: collect with the privileged expert in batched worlds, save, load.

Owns the demo file format (versioned `.npz`, written atomically: a killed run leaves no half file)
and its loader, which returns episodes in exactly the layout `buffer.insert_episodes` consumes.
Collection runs the jitted `BatchedEnv.step` and a jitted, vmapped expert; the host loop only
assembles episodes.

File layout (format "symmgrid_mjx.demos", version 1): per camera `frames/<cam>` (sum_i (T_i + 1), H,
W, 3) uint8 with each episode's T_i + 1 observation frames stored once; `state` (sum_i (T_i + 1), 19);
`actions` (sum T_i, A); `rewards`, `masks`, `dones` (sum T_i,); `reset_pose` (episodes, 7);
`lengths` (episodes,); `meta` (JSON: format, version, task, cameras, image_size, seed, ...).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from symmgrid_mjx.envs.base import BatchedEnv, EnvConfig
from symmgrid_mjx.envs.registry import get_task, make_env
from symmgrid_mjx.fileio import atomic_write_npz

FORMAT = "symmgrid_mjx.demos"
VERSION = 1
Episode = dict[str, Any]


def collect_demos(
    config: EnvConfig,
    num_episodes: int | None = None,
    seed: int = 0,
    num_worlds: int = 8,
    noise: float = 0.05,
    max_env_steps: int | None = None,
    progress: bool = True,
    batched: BatchedEnv | None = None,
) -> tuple[list[Episode], dict[str, Any]]:
    """Successful expert episodes (observations, actions, rewards, masks, dones, next_observations,
    reset_pose; leaves with a leading time axis) and collection stats. `batched`: reuse a compiled env
    (its worlds and config win over `num_worlds`/`config`)."""
    rec = get_task(config.task)
    n_eps = rec.params.num_demos if num_episodes is None else num_episodes
    if not isinstance(n_eps, int) or n_eps < 1:
        raise ValueError(f"num_episodes={num_episodes!r} is invalid; allowed: a positive integer")
    be = batched if batched is not None else BatchedEnv(make_env(config, num_worlds))
    num_worlds = be.num_worlds
    expert = jax.jit(jax.vmap(lambda info, k: rec.expert(info, k, noise)))
    key = jax.random.PRNGKey(seed)
    key, k0 = jax.random.split(key)
    s = be.reset(k0)
    cur: list[dict[str, list]] = [_new_ep(s, w) for w in range(num_worlds)]
    done_eps: list[Episode] = []
    attempts = successes = 0
    limit = max_env_steps or 20 * n_eps * rec.params.max_episode_steps
    bar = _bar(n_eps, progress, "demos")
    steps = 0
    while len(done_eps) < n_eps and steps < limit:
        key, ka, ks = jax.random.split(key, 3)
        a = expert(s.info, jax.random.split(ka, num_worlds))
        s = be.step(s, a, ks)
        steps += 1
        host = jax.device_get({"obs": s.obs, "r": s.reward, "d": s.done, "fresh": s.info["reset_step"],
                               "succ": s.metrics["success"], "trunc": s.info["truncation"]})
        a = np.asarray(a)
        for w in range(num_worlds):
            if host["fresh"][w] > 0:  # this world was reset in this step: a new episode starts here
                cur[w] = _new_ep_host(host["obs"], w, np.asarray(s.info["reset_pose"][w]))
                continue
            ep = cur[w]
            ep["actions"].append(a[w])
            ep["rewards"].append(float(host["r"][w]))
            ep["dones"].append(bool(host["d"][w] > 0))
            ep["masks"].append(0.0 if host["succ"][w] > 0 else 1.0)  # time-limit ends keep bootstrapping
            ep["frames"].append({k: np.asarray(v[w]) for k, v in host["obs"].items()})
            if host["d"][w] > 0:
                attempts += 1
                if host["succ"][w] > 0 and len(done_eps) < n_eps:
                    successes += 1
                    done_eps.append(_finish(ep))
                    bar.update(1)
                elif host["succ"][w] > 0:
                    successes += 1
    bar.close()
    if len(done_eps) < n_eps:
        raise RuntimeError(f"expert produced {len(done_eps)} of {n_eps} successful demos in {steps} steps")
    stats = {"attempts": attempts, "successes": successes, "env_steps": steps, "num_worlds": num_worlds}
    return done_eps, stats


def _new_ep(s, w: int) -> dict[str, list]:
    host = jax.device_get(s.obs)
    return _new_ep_host(host, w, np.asarray(s.info["reset_pose"][w]))


def _new_ep_host(obs: dict, w: int, reset_pose: np.ndarray) -> dict[str, Any]:
    return {"frames": [{k: np.asarray(v[w]) for k, v in obs.items()}], "actions": [], "rewards": [],
            "masks": [], "dones": [], "reset_pose": reset_pose}


def _finish(ep: dict[str, Any]) -> Episode:
    frames = {k: np.stack([f[k] for f in ep["frames"]]) for k in ep["frames"][0]}
    t = len(ep["actions"])
    return {
        "observations": {k: v[:-1] for k, v in frames.items()},
        "next_observations": {k: v[1:] for k, v in frames.items()},
        "actions": np.stack(ep["actions"]).astype(np.float32),
        "rewards": np.asarray(ep["rewards"], np.float32),
        "masks": np.asarray(ep["masks"], np.float32),
        "dones": np.asarray(ep["dones"], bool),
        "reset_pose": np.tile(np.asarray(ep["reset_pose"], np.float32), (t, 1)),
    }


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

