"""The one policy-apply function, used by sim evaluation, by training-time acting and by robot deploy.

Owns `policy_apply` (pure, jittable; batched or single observations, SERL's horizon-1 axis accepted),
the `PolicySpec` that a checkpoint carries (task, observation keys -> shape/dtype, action_dim), the spec
check the hardware adapter runs (`check_spec_compatible`), and `Policy` / `load_policy` for the host
side (`Policy.__call__` runs a jitted `policy_apply` on NumPy observations).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx import checkpoint as ckpt
from symmgrid_mjx.agents import networks as nets
from symmgrid_mjx.robot import serl

SPEC_FORMAT = 1


def _as_policy_params(params: Any) -> nets.PolicyParams:
    if isinstance(params, nets.PolicyParams):
        return params
    if hasattr(params, "policy_params"):  # an RLPDAgent
        return params.policy_params()
    raise TypeError(f"expected PolicyParams or an agent with .policy_params(); got {type(params).__name__}")


def _normalise_obs(
    obs: Mapping[str, Any], cfg: nets.NetworkConfig
) -> tuple[dict[str, jax.Array], bool]:
    """Select the keys the networks read; return (batched obs, was_single).

    The reference entry is `state` (base rank 1) or else the first camera (base rank 3). Rank base:
    a single observation (a batch axis is added, and removed from the output). Rank base+1: a batch.
    Rank base+2 with axis 1 of size 1: a batch with SERL's horizon-1 axis (squeezed). A single
    horizon-1 observation (rank base+1, leading 1) is indistinguishable from a batch of one and is
    treated as one: the output is then (1, action_dim).
    """
    keys = list(cfg.image_keys) + (["state"] if cfg.use_proprio else [])
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(f"observation lacks keys {missing}; have {sorted(obs)}")
    ref = "state" if cfg.use_proprio else cfg.image_keys[0]
    base = {k: 3 for k in cfg.image_keys} | {"state": 1}
    extra = jnp.ndim(obs[ref]) - base[ref]
    if extra not in (0, 1, 2):
        r = base[ref]
        raise ValueError(f"observation {ref!r} has shape {jnp.shape(obs[ref])}; expected rank "
                         f"{r} (single), {r + 1} (batch) or {r + 2} (batch, horizon 1)")
    out = {}
    for k in keys:
        x = jnp.asarray(obs[k])
        if x.ndim != base[k] + extra:
            raise ValueError(f"observation {k!r} has shape {x.shape}, "
                             f"inconsistent with {ref!r} {jnp.shape(obs[ref])}")
        if extra == 0:
            x = x[None]
        elif extra == 2:
            if x.shape[1] != 1:
                raise ValueError(f"observation {k!r} shape {x.shape}: only a horizon axis of 1 is supported")
            x = x[:, 0]
        out[k] = x
    return out, extra == 0


def policy_apply(
    actor_params_or_agent: Any,
    observations: Mapping[str, Any],
    rng: jax.Array | None = None,
    deterministic: bool = True,
) -> jax.Array:
    """Actions in [-1, 1]: tanh(mean) if deterministic, else a tanh-Gaussian sample (needs `rng`).

    `actor_params_or_agent`: a `PolicyParams` or an `RLPDAgent`. Output (B, A) for a batch, (A,) for a
    single observation. Pure and jittable (mark `deterministic` static when jitting).
    """
    p = _as_policy_params(actor_params_or_agent)
    obs, single = _normalise_obs(observations, p.config)
    emb = nets.encode(p.config, p.encoder, obs)
    mean, std = nets.actor_dist(p.config, p.actor, emb)
    if deterministic:
        actions = jnp.tanh(mean)
    else:
        if rng is None:
            raise ValueError("policy_apply(deterministic=False) needs an rng key")
        actions, _ = nets.sample_tanh_gaussian(mean, std, rng)
    return actions[0] if single else actions


policy_apply_jit = jax.jit(policy_apply, static_argnames=("deterministic",))


# ----------------------------------------------------------------------------------------------
# The policy spec: what a checkpoint expects of the observation and action spaces.


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """task name, per-sample observation shapes/dtypes (sorted by key) and the action dimension."""

    task: str
    action_dim: int
    observations: tuple[tuple[str, tuple[int, ...], str], ...]

    def obs_dict(self) -> dict[str, tuple[tuple[int, ...], str]]:
        return {k: (s, d) for k, s, d in self.observations}

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": SPEC_FORMAT,
            "task": self.task,
            "action_dim": self.action_dim,
            "observations": {k: {"shape": list(s), "dtype": d} for k, s, d in self.observations},
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicySpec:
        if d.get("format", SPEC_FORMAT) != SPEC_FORMAT:
            raise ValueError(f"policy spec format {d.get('format')!r} unsupported; expected {SPEC_FORMAT}")
        obs = tuple(sorted((k, tuple(int(n) for n in v["shape"]), str(v["dtype"]))
                           for k, v in d["observations"].items()))
        return cls(task=str(d["task"]), action_dim=int(d["action_dim"]), observations=obs)

    @classmethod
    def from_json(cls, text: str) -> PolicySpec:
        return cls.from_dict(json.loads(text))


def spec_from_observation(
    obs_example: Mapping[str, Any], action_dim: int, task: str, batched: bool = False
) -> PolicySpec:
    """Spec of one observation (dict of arrays). `batched=True` drops a leading batch axis first; a
    leading axis of size 1 on every entry (SERL's horizon 1) is then dropped too."""
    arrs = {k: np.asarray(v) for k, v in obs_example.items()}
    if batched:
        arrs = {k: v[0] for k, v in arrs.items()}
    if arrs and all(v.ndim >= 1 and v.shape[0] == 1 for v in arrs.values()):
        arrs = {k: v[0] for k, v in arrs.items()}
    obs = tuple(sorted((k, tuple(int(n) for n in v.shape), str(v.dtype)) for k, v in arrs.items()))
    return PolicySpec(task=task, action_dim=int(action_dim), observations=obs)


def _to_spec(s: PolicySpec | Mapping[str, Any]) -> PolicySpec:
    return s if isinstance(s, PolicySpec) else PolicySpec.from_dict(s)


def check_spec_compatible(a: PolicySpec | Mapping[str, Any], b: PolicySpec | Mapping[str, Any]) -> None:
    """Raise ValueError with a one-line diff unless task, action_dim and every observation key's shape
    and dtype agree (a: e.g. the checkpoint's spec, b: the robot env's)."""
    a, b = _to_spec(a), _to_spec(b)
    diffs = []
    if a.task != b.task:
        diffs.append(f"task {a.task!r} != {b.task!r}")
    if a.action_dim != b.action_dim:
        diffs.append(f"action_dim {a.action_dim} != {b.action_dim}")
    oa, ob = a.obs_dict(), b.obs_dict()
    for k in sorted(set(oa) | set(ob)):
        if k not in ob:
            diffs.append(f"{k} only in first")
        elif k not in oa:
            diffs.append(f"{k} only in second")
        elif oa[k] != ob[k]:
            diffs.append(f"{k} {list(oa[k][0])}/{oa[k][1]} != {list(ob[k][0])}/{ob[k][1]}")
    if diffs:
        raise ValueError("policy spec mismatch: " + "; ".join(diffs))


# ----------------------------------------------------------------------------------------------
# Host-side policy object.


class Policy:
    """A loaded policy for the hardware adapter: `policy(obs) -> np.ndarray (action_dim,)`."""

    def __init__(self, params: nets.PolicyParams, spec: PolicySpec) -> None:
        self.params = params
        self.spec = spec

    def __call__(
        self, obs: Mapping[str, np.ndarray], rng: jax.Array | None = None, deterministic: bool = True
    ) -> np.ndarray:
        """One observation (optionally with SERL's horizon-1 axis) -> float32 actions (action_dim,)."""
        want = self.spec.obs_dict()
        single = {}
        for k in (k for k in want if k in self.params.config.image_keys or k == "state"):
            if k not in obs:
                raise ValueError(f"observation lacks key {k!r}; spec keys {sorted(want)}")
            x = np.asarray(obs[k])
            shape, dtype = want[k]
            if x.shape == (1,) + shape:
                x = x[0]
            if x.shape != shape:
                raise ValueError(f"observation {k!r} shape {x.shape} != spec {shape}")
            single[k] = x.astype(dtype, copy=False)
        out = policy_apply_jit(self.params, single, rng=rng, deterministic=deterministic)
        return np.asarray(out, np.float32)


def load_policies(run_dir_or_ckpt: str | os.PathLike) -> list[Policy]:
    """The checkpoint's policies by direction (`task_id`): [forward, backward] for a reset-free run's
    checkpoint (its policy and its "backward" one), else [its policy]."""
    names = ckpt.policy_names(run_dir_or_ckpt)
    return [load_policy(run_dir_or_ckpt)] + [load_policy(run_dir_or_ckpt, n) for n in serl.DIRECTIONS[1:]
                                             if n in names]


def load_policy(run_dir_or_ckpt: str | os.PathLike, name: str | None = None) -> Policy:
    """Load the policy of a checkpoint dir, or of a run dir's latest checkpoint; `name`: one of its further
    named policies instead (`checkpoint.policy_names`; relocation: "backward")."""
    trees, net_cfg, spec = ckpt.restore_policy(run_dir_or_ckpt, name)
    cfg = nets.NetworkConfig.from_dict(net_cfg)
    params = nets.PolicyParams(
        encoder=jax.tree.map(jnp.asarray, trees["encoder"]),
        actor=jax.tree.map(jnp.asarray, trees["actor"]),
        config=cfg,
    )
    if spec is None:
        raise ValueError(f"checkpoint {os.fspath(run_dir_or_ckpt)!r} has no policy spec")
    return Policy(params, PolicySpec.from_dict(spec))
