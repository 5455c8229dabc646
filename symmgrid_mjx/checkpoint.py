"""Checkpoints of a run: an arbitrary training-state pytree (agent + RNG + counters), the deployable
policy (encoder + actor params with their network config) and the policy spec JSON.

Layout: RUN_DIR/checkpoints/ckpt_<step:010d>/ holding
  state/        orbax PyTree checkpoint of the training state (restored into a target structure)
  policy/       orbax PyTree checkpoint of {"encoder", "actor"} as NumPy arrays (topology-free, so a
                GPU-trained policy restores on the robot's CPU host)
  policy_<name>/  the same for each further named policy (relocation: policy/ is the forward policy,
                policy_backward/ the backward one), listed in meta.json's "policies"
  meta.json     {"step", "network_config", "policy_spec", "metadata", "policies"}
Atomic: everything is written into RUN_DIR/checkpoints/.tmp_<...>/ and renamed into place, so a
directory named ckpt_* is always complete. Keeps the newest `keep` checkpoints. Nothing here is jitted.
Imports no agent code: the policy is found by duck typing (`.policy_params()`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

CKPT_DIR = "checkpoints"
_CKPT_RE = re.compile(r"^ckpt_(\d+)$")


def _checkpointer() -> ocp.Checkpointer:
    return ocp.PyTreeCheckpointer()  # synchronous: the save is complete when it returns


def _find_policy(state: Any) -> Any:
    """The state's PolicyParams: the state itself (an agent) or a top-level entry/attribute that is one."""
    if hasattr(state, "policy_params"):
        return state.policy_params()
    children = state.values() if isinstance(state, Mapping) else getattr(state, "__dict__", {}).values()
    for v in children:
        if hasattr(v, "policy_params"):
            return v.policy_params()
    return None


def _spec_dict(spec: Any) -> dict[str, Any] | None:
    if spec is None:
        return None
    return spec.to_dict() if hasattr(spec, "to_dict") else dict(spec)


def checkpoint_dirs(run_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoints of a run, oldest first."""
    root = Path(run_dir).resolve() / CKPT_DIR  # orbax wants absolute paths
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := _CKPT_RE.match(p.name)) and p.is_dir()]
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    dirs = checkpoint_dirs(run_dir)
    return dirs[-1] if dirs else None


def save_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    state: Any,
    *,
    policy: Any = None,
    policies: Mapping[str, Any] | None = None,
    spec: Any = None,
    metadata: Mapping[str, Any] | None = None,
    keep: int = 3,
) -> Path:
    """Write checkpoint `step` atomically and prune to the newest `keep`; returns its directory.

    `policy`: a PolicyParams (default: found in `state` via `.policy_params()`; omitted if none).
    `policies`: further named PolicyParams of the same network and spec (`restore_policy(name=)`).
    `spec`: a PolicySpec or its dict (stored in meta.json). `metadata`: JSON-serialisable extras.
    """
    if keep < 1:
        raise ValueError(f"keep={keep} invalid; allowed: >= 1")
    root = Path(run_dir).resolve() / CKPT_DIR  # orbax wants absolute paths
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp_*"):  # leftovers of a killed save
        shutil.rmtree(stale, ignore_errors=True)
    final = root / f"ckpt_{int(step):010d}"
    tmp = root / f".tmp_{final.name}_{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    ckptr = _checkpointer()
    ckptr.save(tmp / "state", jax.device_get(state))
    policy = policy if policy is not None else _find_policy(state)
    meta: dict[str, Any] = {"step": int(step), "policy_spec": _spec_dict(spec),
                            "metadata": dict(metadata or {}), "network_config": None}
    if policy is not None:
        named = {"": policy, **dict(policies or {})}
        for name, pp in named.items():
            if name and not re.fullmatch(r"[a-z][a-z0-9_]*", name):
                raise ValueError(f"policy name {name!r} is invalid; allowed: lower-case letters, digits, _")
            trees = {"encoder": pp.encoder, "actor": pp.actor}
            ckptr.save(tmp / _policy_dir(name), jax.tree.map(np.asarray, trees))
        meta["network_config"] = policy.config.to_dict()
        meta["policies"] = [n for n in named if n]
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True))
    if final.exists():  # re-saving a step replaces it
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in checkpoint_dirs(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint dir as given, or the latest one of a run dir (or of its checkpoints/ dir)."""
    p = Path(path).resolve()
    if (p / "meta.json").is_file():
        return p
    latest = latest_checkpoint(p.parent if p.name == CKPT_DIR else p)
    if latest is not None:
        return latest
    raise FileNotFoundError(f"no checkpoint at {os.fspath(path)!r} (expected a run dir or a ckpt_* dir)")


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    return json.loads((resolve_checkpoint(path) / "meta.json").read_text())


def restore_checkpoint(path: str | os.PathLike, target: Any) -> tuple[Any, dict[str, Any]]:
    """Restore the training state into `target`'s structure (dtypes, shardings); returns (state, meta).

    `path`: a ckpt_* dir or a run dir (latest checkpoint). Static fields (e.g. the AgentConfig) come from
    `target`, so build it with the run's resolved config."""
    ck = resolve_checkpoint(path)
    restore_args = jax.tree.map(_restore_args, target)
    state = _checkpointer().restore(ck / "state", item=target, restore_args=restore_args)
    state = jax.tree.map(_like, target, state)
    return state, read_meta(ck)


def _restore_args(x: Any) -> ocp.RestoreArgs:
    if isinstance(x, jax.Array):
        return ocp.ArrayRestoreArgs(sharding=x.sharding, global_shape=x.shape, dtype=x.dtype)
    if isinstance(x, np.ndarray | np.generic):
        return ocp.RestoreArgs(restore_type=np.ndarray, dtype=x.dtype)
    return ocp.RestoreArgs(restore_type=type(x))  # Python scalars, str


def _like(target: Any, value: Any) -> Any:
    """Give restored leaves the target leaf's kind (a NumPy scalar stays a NumPy scalar)."""
    if isinstance(target, np.generic):
        return target.dtype.type(np.asarray(value))
    return value


def _policy_dir(name: str) -> str:
    return f"policy_{name}" if name else "policy"


def policy_names(path: str | os.PathLike) -> list[str]:
    """The checkpoint's further named policies (`save_checkpoint(policies=)`), e.g. ["backward"]."""
    return list(read_meta(path).get("policies", []))


def restore_policy(
    path: str | os.PathLike, name: str | None = None,
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None]:
    """({"encoder", "actor"} as NumPy trees, network_config dict, policy_spec dict or None) of the
    checkpoint's policy, or of its further policy `name`."""
    ck = resolve_checkpoint(path)
    meta = read_meta(ck)
    if meta.get("network_config") is None or not (ck / "policy").is_dir():
        raise ValueError(f"checkpoint {os.fspath(ck)!r} holds no policy")
    if name and name not in meta.get("policies", []):
        raise ValueError(f"policy {name!r} is invalid for checkpoint {os.fspath(ck)!r}; allowed: "
                         f"{', '.join(meta.get('policies', [])) or 'none (it holds one policy)'}")
    ckptr = _checkpointer()
    md = ckptr.metadata(ck / _policy_dir(name or ""))
    tree = md.item_metadata.tree if hasattr(md, "item_metadata") else md
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    trees = ckptr.restore(ck / _policy_dir(name or ""), restore_args=args)
    return trees, meta["network_config"], meta.get("policy_spec")
