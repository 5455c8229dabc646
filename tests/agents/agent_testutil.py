"""Shared tiny agent and batches for tests/agents (cached so each jit compiles once per session)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from symmgrid_mjx.agents import AgentConfig, NetworkConfig, RLPDAgent

B, H, A = 16, 32, 6
CAMS = ("wrist_1", "wrist_2")
TINY_NET = dict(action_dim=A, image_keys=CAMS, conv_features=(8, 8), hidden_dims=(32, 32), bottleneck_dim=16,
                proprio_latent_dim=8)
TINY = dict(num_critics=4, critic_subsample_size=2)
NET_FIELDS = {f.name for f in dataclasses.fields(NetworkConfig)}


def tiny_config(**overrides: object) -> AgentConfig:
    """The tiny agent's config; `overrides` may name AgentConfig or NetworkConfig fields."""
    net = {k: v for k, v in overrides.items() if k in NET_FIELDS}
    agent = {k: v for k, v in overrides.items() if k not in NET_FIELDS}
    return AgentConfig(network=NetworkConfig(**{**TINY_NET, **net}), **{**TINY, **agent})


def make_obs(rng: np.random.Generator, lead: tuple[int, ...]) -> dict[str, np.ndarray]:
    obs = {"state": rng.normal(size=lead + (19,)).astype(np.float32)}
    for c in CAMS:
        obs[c] = rng.integers(0, 256, lead + (H, H, 3), dtype=np.uint8)
    return obs


def make_batch(seed: int = 0, lead: tuple[int, ...] = (B,)) -> dict[str, object]:
    r = np.random.default_rng(seed)
    return {
        "observations": make_obs(r, lead),
        "next_observations": make_obs(r, lead),
        "actions": r.uniform(-1, 1, lead + (A,)).astype(np.float32),
        "rewards": (r.uniform(size=lead) < 0.3).astype(np.float32),
        "masks": (r.uniform(size=lead) < 0.9).astype(np.float32),
        "copy_index": np.zeros(lead, np.int32),  # extra key: must be ignored
    }


@functools.cache
def tiny_agent(seed: int = 0, **overrides: object) -> RLPDAgent:
    obs = make_batch(seed)["observations"]
    return RLPDAgent.create(tiny_config(**overrides), obs, jax.random.PRNGKey(seed))
