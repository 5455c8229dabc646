"""On-device symmetric replay buffer (brax style: a frozen `ReplaySpec` + a `ReplayState` pytree).

Owns: storage of real transitions from N parallel worlds (each image frame stored once; next-obs
frames by pointer), uniform sampling of (real transition, copy k) with the symmetry applied by
`symmgrid_mjx.symmetry.apply_copy`, 50/50 demo+online mixing, episode loading and the capacity
arithmetic (`real_capacity`). `init`, `insert`, `insert_sequence`, `sample` and `sample_mixed` are
pure and jittable (spec static, state donated: see `make_buffer`); `insert_episodes` is a host loader
around a jitted `insert_sequence`. Per-run values are data, so runs vmapped together share one
compiled program: the real capacity (`init(spec, capacity)` -> `ReplayState.lane_limit`) and the grid
(`sample(..., grid=GridParams)`).

Storage: the buffer is split into N lanes, one per world; lane w holds world w's last l transitions
in time order (a ring of l = `lane_limit` <= L = `lane_capacity` slots, L being the static allocation)
and its own frame ring of F >= L + 1 slots per camera. Each insert writes the obs frame at the lane's
frame cursor f and next_obs at f + 1, then advances the cursor by 1 + done: when the episode goes on,
the next insert's obs (the same image) overwrites slot f + 1; at an episode end the true final frame
stays and the reset obs goes to f + 2. A transition stores only the absolute index f of its obs frame;
next_obs is always frame f + 1. It is valid while frame f is among the last F written; the lane's
oldest valid transition is tracked at insert, so no stale frame is ever sampled, however short the
episodes (they then shorten the lane's usable length instead; see `size`).

An optional `valid` field (N,) marks transitions never to be sampled, e.g. the reset step of an env
with delayed auto-reset (`envs.BatchedEnv`): they keep the frame stream intact but are skipped by
`sample`, which draws 2x candidates and keeps the first valid ones (uniform over valid transitions).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx.symmetry import GridParams, SymmetryConfig, TransitionLayout, apply_copy, draw_copies

Batch = dict[str, Any]
_TRANSITION_KEYS = ("observations", "actions", "rewards", "masks", "dones", "next_observations", "reset_pose")


def _check_positive(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
        raise ValueError(f"{name}={v!r} is invalid; allowed: a positive integer")


def real_capacity(capacity: int, unit: str, K: int) -> int:
    """Host: real transitions for `capacity` counted in `unit` ("real", or "virtual" = real x K^2)."""
    _check_positive("capacity", capacity)
    _check_positive("K", K)
    if unit not in ("real", "virtual"):
        raise ValueError(f"capacity_unit={unit!r} is invalid; allowed: real, virtual")
    real = int(capacity) if unit == "real" else int(capacity) // (int(K) * int(K))
    if real < 1:
        raise ValueError(f"virtual capacity={capacity} < K^2={int(K) * int(K)}; allowed: >= K^2")
    return real


@dataclasses.dataclass(frozen=True)
class ReplaySpec:
    """Static description of one buffer. Hashable; build with `ReplaySpec.create`."""

    num_worlds: int  # N, the leading axis of every insert
    lane_capacity: int  # L real transitions per world allocated (a run may use fewer: lane_limit)
    frame_capacity: int  # F frame slots per world and camera
    state_dim: int
    action_dim: int
    image_shapes: tuple[tuple[str, tuple[int, ...], str], ...]  # (key, (H, W, C), dtype name)
    symmetry: SymmetryConfig
    layout: TransitionLayout

    @classmethod
    def create(
        cls,
        layout: TransitionLayout,
        symmetry: SymmetryConfig,
        num_worlds: int,
        capacity: int,
        image_shapes: Mapping[str, tuple[int, ...]],
        action_dim: int,
        capacity_unit: Literal["real", "virtual"] = "real",
        episode_length_hint: int = 20,
        image_dtype: str = "uint8",
        max_transitions: int | None = None,
    ) -> ReplaySpec:
        """capacity in real transitions, or in virtual entries (real = virtual // K^2, as the paper's
        3.6M with K = 27 -> 4938; see `real_capacity`). Real capacity is rounded up to a multiple of
        num_worlds. episode_length_hint: the shortest mean episode length for which every lane holds
        its full L transitions (frame slots F = L + ceil(L / hint) + 1; shorter episodes stay correct).
        max_transitions: the most transitions (all worlds) the run will ever insert, T per world; caps
        the allocation at L <= T and F at what those L need by the same rule (and never above the 2T
        frames T inserts can write): for episodes of >= hint steps on average, the condition the full
        buffer's F assumes, no stored or sampled value changes; shorter ones only evict the run's oldest
        transitions sooner. For runs of different capacities in one allocation, create with the largest
        and pass each run's to `init`."""
        for name, v in (("num_worlds", num_worlds), ("capacity", capacity), ("action_dim", action_dim),
                        ("episode_length_hint", episode_length_hint)):
            _check_positive(name, v)
        if max_transitions is not None:
            _check_positive("max_transitions", max_transitions)
        lane = math.ceil(real_capacity(capacity, capacity_unit, symmetry.K) / num_worlds)
        steps = math.inf if max_transitions is None else math.ceil(max_transitions / num_worlds)
        lane = min(lane, steps)
        # T inserts write at most 2T frames (the cursor moves <= 2 per insert, once more per episode end)
        frames = min(lane + math.ceil(lane / episode_length_hint) + 1, 2 * steps)
        keys = set(image_shapes)
        if keys != set(layout.image_keys):
            raise ValueError(f"image keys {sorted(keys)} are invalid; allowed: {sorted(layout.image_keys)}")
        shapes = tuple((k, tuple(int(s) for s in image_shapes[k]), image_dtype) for k in layout.image_keys)
        for k, s, _ in shapes:
            if len(s) != 3:
                raise ValueError(f"image shape {s} of {k!r} is invalid; allowed: (H, W, C)")
        return cls(int(num_worlds), lane, frames, layout.state_dim, int(action_dim), shapes, symmetry, layout)

    @property
    def capacity(self) -> int:
        """Real transitions held when full (the allocation; a run's `lane_limit` may use less)."""
        return self.num_worlds * self.lane_capacity

    @property
    def virtual_capacity(self) -> int:
        return self.capacity * self.symmetry.num_copies

    @property
    def bytes_per_transition(self) -> float:
        """Storage bytes per real transition (frames included); does not depend on K."""
        per_lane = self.frame_capacity * sum(
            math.prod(s) * np.dtype(d).itemsize for _, s, d in self.image_shapes)
        per_slot = 4 * (2 * self.state_dim + self.action_dim + 2 + 7) + 2 + 4  # + dones, valid, frame index
        return per_slot + per_lane / self.lane_capacity


class ReplayState(NamedTuple):
    """Buffer contents; transition fields are (N, L, ...), frames (N, F, H, W, C). Vmappable (one run
    per row): `lane_limit` is a run's own ring length inside the shared allocation."""

    state: jnp.ndarray
    next_state: jnp.ndarray
    actions: jnp.ndarray
    rewards: jnp.ndarray
    masks: jnp.ndarray
    dones: jnp.ndarray
    reset_pose: jnp.ndarray
    obs_frame: jnp.ndarray  # absolute frame index of the obs frame; next_obs is obs_frame + 1
    valid: jnp.ndarray  # (N, L) bool: samplable
    frames: dict[str, jnp.ndarray]
    t: jnp.ndarray  # (N,) transitions inserted into each lane
    frame_next: jnp.ndarray  # (N,) absolute index of the next obs frame to write
    oldest: jnp.ndarray  # (N,) absolute index of the lane's oldest valid transition
    lane_limit: jnp.ndarray  # () int32 real transitions per lane (ring length), <= lane_capacity


def init(spec: ReplaySpec, capacity: int | jax.Array | None = None) -> ReplayState:
    """An empty buffer (all storage allocated on the default device). capacity: this run's real
    transitions, <= spec.capacity (default: spec.capacity); lane_limit = ceil(capacity / N) clipped to
    [1, L]. It may be traced, e.g. vmap(lambda c: init(spec, c))(per_run_capacities); the lane_limit
    of a run whose capacity is counted in virtual entries comes from `real_capacity` (host)."""
    n, lane, f = spec.num_worlds, spec.lane_capacity, spec.frame_capacity
    if capacity is None:
        limit = jnp.asarray(lane, jnp.int32)
    else:
        if isinstance(capacity, int | np.integer):
            _check_positive("capacity", capacity)
            capacity = min(int(capacity), spec.capacity)  # fits int32
        c = jnp.asarray(capacity, jnp.int32)
        limit = jnp.clip((c + n - 1) // n, 1, lane).astype(jnp.int32)
    z = lambda *s, dt=jnp.float32: jnp.zeros((n, lane) + s, dt)  # noqa: E731
    return ReplayState(
        state=z(spec.state_dim), next_state=z(spec.state_dim), actions=z(spec.action_dim),
        rewards=z(), masks=z(), dones=z(dt=jnp.bool_), reset_pose=z(7), obs_frame=z(dt=jnp.int32),
        valid=z(dt=jnp.bool_),
        frames={k: jnp.zeros((n, f) + s, d) for k, s, d in spec.image_shapes},
        t=jnp.zeros((n,), jnp.int32), frame_next=jnp.zeros((n,), jnp.int32), oldest=jnp.zeros((n,), jnp.int32),
        lane_limit=limit,
    )


def size(spec: ReplaySpec, state: ReplayState) -> jnp.ndarray:
    """Number of valid (samplable) real transitions."""
    return jnp.sum(state.t - state.oldest)


def _check(spec: ReplaySpec, tr: Mapping[str, Any], lead: tuple[int, ...]) -> None:
    missing = [k for k in _TRANSITION_KEYS if k not in tr]
    if missing:
        raise ValueError(f"transition lacks {missing}; allowed keys: {', '.join(_TRANSITION_KEYS)}")
    sk = spec.layout.state_key
    want = {"actions": (spec.action_dim,), "rewards": (), "masks": (), "dones": (), "reset_pose": (7,)}
    for part in ("observations", "next_observations"):
        want[f"{part}/{sk}"] = (spec.state_dim,)
        for k, s, _ in spec.image_shapes:
            want[f"{part}/{k}"] = s
    for name, shape in want.items():
        part, _, sub = name.partition("/")
        v = tr[part][sub] if sub else tr[part]
        if tuple(np.shape(v)) != lead + shape:
            raise ValueError(f"{name} has shape {tuple(np.shape(v))}; allowed: {lead + shape}")


def insert(spec: ReplaySpec, state: ReplayState, transition: Mapping[str, Any],
           active: jax.Array | None = None) -> ReplayState:
    """Add one transition per world; every leaf has a leading axis N (see the module docstring). `active`
    (N,) bool: lanes where it is False are left as they are (nothing written, no cursor moved), e.g. the
    worlds another policy acts in; a lane may only skip between episodes (its last insert was a done)."""
    _check(spec, transition, (spec.num_worlds,))
    n, lane, f = spec.num_worlds, state.lane_limit, spec.frame_capacity
    on = jnp.ones((n,), jnp.bool_) if active is None else jnp.asarray(active, jnp.bool_)
    obs, nxt, sk = transition["observations"], transition["next_observations"], spec.layout.state_key
    w = jnp.arange(n)
    slot = state.t % lane
    f0 = state.frame_next
    def keep(new: jnp.ndarray, old: jnp.ndarray) -> jnp.ndarray:  # per lane: the new value where active
        if active is None:  # every lane: a plain write
            return new
        return jnp.where(on.reshape((n,) + (1,) * (jnp.ndim(new) - 1)), new, old)

    def put_frame(buf: jnp.ndarray, i: jnp.ndarray, v: Any) -> jnp.ndarray:
        return buf.at[w, i % f].set(keep(jnp.asarray(v, buf.dtype), buf[w, i % f]))

    frames = {k: put_frame(put_frame(state.frames[k], f0, obs[k]), f0 + 1, nxt[k]) for k, _, _ in spec.image_shapes}

    def put(buf: jnp.ndarray, v: Any) -> jnp.ndarray:
        return buf.at[w, slot].set(keep(jnp.broadcast_to(jnp.asarray(v, buf.dtype), buf[w, slot].shape), buf[w, slot]))

    dones = jnp.asarray(transition["dones"], jnp.bool_)
    obs_frame = put(state.obs_frame, f0)
    step = on.astype(jnp.int32)
    t = state.t + step
    lo = f0 + 2 - f  # frames with absolute index >= lo are intact
    oldest = jnp.maximum(state.oldest, t - lane)
    for _ in range(2):  # the frame cursor moves <= 2 per insert and each transition owns >= 1 frame
        stale = (obs_frame[w, oldest % lane] < lo) & (oldest < t - 1) & on
        oldest = oldest + stale.astype(jnp.int32)
    return ReplayState(
        state=put(state.state, obs[sk]), next_state=put(state.next_state, nxt[sk]),
        actions=put(state.actions, transition["actions"]), rewards=put(state.rewards, transition["rewards"]),
        masks=put(state.masks, transition["masks"]), dones=put(state.dones, dones),
        reset_pose=put(state.reset_pose, transition["reset_pose"]), obs_frame=obs_frame,
        valid=put(state.valid, transition.get("valid", jnp.ones((n,), jnp.bool_))), frames=frames,
        t=t, frame_next=f0 + step * (1 + dones.astype(jnp.int32)), oldest=oldest, lane_limit=state.lane_limit,
    )


def insert_sequence(spec: ReplaySpec, state: ReplayState, transitions: Mapping[str, Any]) -> ReplayState:
    """`insert` over a leading time axis: every leaf is (T, N, ...); a lax.scan (jittable)."""
    tr = jax.tree.map(jnp.asarray, dict(transitions))
    return jax.lax.scan(lambda s, x: (insert(spec, s, x), None), state, tr)[0]


def insert_episodes(
    spec: ReplaySpec, state: ReplayState, episodes: Sequence[Mapping[str, Any]]
) -> ReplayState:
    """Host loader for a buffer with num_worlds = 1 (e.g. demos): each episode's leaves have a leading
    time axis T_i; its last step is marked done. One jitted scan over the concatenation."""
    if spec.num_worlds != 1:
        raise ValueError(f"insert_episodes needs num_worlds=1, got {spec.num_worlds}; use insert_sequence")
    if not episodes:
        return state
    eps = []
    for ep in episodes:
        ep = jax.tree.map(np.asarray, dict(ep))
        dones = np.array(ep["dones"], bool)
        dones[-1] = True
        eps.append({**ep, "dones": dones})
    seq = jax.tree.map(lambda *xs: np.concatenate(xs, 0)[:, None], *eps)
    return _insert_sequence_jit(spec, state, seq)


_insert_sequence_jit = jax.jit(insert_sequence, static_argnums=0, donate_argnums=1)


def _gather(spec: ReplaySpec, state: ReplayState, key: jax.Array, batch_size: int) -> tuple[Batch, ...]:
    lane_n = state.t - state.oldest  # valid transitions per lane (a contiguous newest suffix)
    cum = jnp.cumsum(lane_n)
    n_cand = 2 * batch_size  # candidates; the first `batch_size` samplable ones are kept
    u = jax.random.randint(key, (n_cand,), 0, jnp.maximum(cum[-1], 1))
    w = jnp.minimum(jnp.searchsorted(cum, u, side="right"), spec.num_worlds - 1).astype(jnp.int32)
    j = state.t[w] - 1 - (u - (cum[w] - lane_n[w]))  # absolute transition index, uniform over stored ones
    slot = j % state.lane_limit
    ok = state.valid[w, slot] & (cum[-1] > 0)
    keep = jnp.argsort(~ok, stable=True)[:batch_size]  # i.i.d. candidates: first valid ones stay uniform
    w, slot, ok = w[keep], slot[keep], ok[keep]
    f0 = state.obs_frame[w, slot]
    sk, fc = spec.layout.state_key, spec.frame_capacity
    obs = {sk: state.state[w, slot], **{k: state.frames[k][w, f0 % fc] for k, _, _ in spec.image_shapes}}
    nxt = {sk: state.next_state[w, slot],
           **{k: state.frames[k][w, (f0 + 1) % fc] for k, _, _ in spec.image_shapes}}
    rest = {"actions": state.actions[w, slot], "rewards": state.rewards[w, slot],
            "masks": state.masks[w, slot]}
    return obs, nxt, rest, state.reset_pose[w, slot], ok


def sample(
    spec: ReplaySpec, state: ReplayState, key: jax.Array, batch_size: int, grid: GridParams | None = None
) -> Batch:
    """Draw (real transition, copy k) uniformly and return the copy: {observations, actions, rewards,
    masks, next_observations, copy_index, copy_valid}. batch_size is static. The buffer must be
    non-empty. grid: this run's (K, width) as data (default: spec.symmetry's; see draw_copies).
    copy_valid is 1.0 unless the config's out_of_box is "mask"/"resample" (see draw_copies)."""
    k_idx, k_copy = jax.random.split(key)
    obs, nxt, rest, reset_pose, ok = _gather(spec, state, k_idx, batch_size)
    sk = spec.layout.state_key
    k, valid = draw_copies(spec.symmetry, spec.layout, k_copy, obs[sk], nxt[sk], reset_pose, grid)
    valid = valid * ok.astype(valid.dtype)  # 0 only if < batch_size of 2x candidates were samplable
    obs, nxt = apply_copy(spec.symmetry, spec.layout, obs, nxt, reset_pose, k, grid)
    return {"observations": obs, **rest, "next_observations": nxt, "copy_index": k, "copy_valid": valid}


def sample_mixed(
    spec_a: ReplaySpec,
    state_a: ReplayState,
    spec_b: ReplaySpec,
    state_b: ReplayState,
    key: jax.Array,
    batch_size: int,
    fraction_a: float = 0.5,
    grid: GridParams | None = None,
) -> Batch:
    """RLPD's mix: round(fraction_a * batch) rows from buffer a (online), the rest from b (demos),
    concatenated a-first, both with the same grid (default: each spec's). Both buffers must share
    observation shapes."""
    na = int(round(fraction_a * batch_size))
    if not 0 < na < batch_size:
        raise ValueError(f"fraction_a={fraction_a} gives {na} of {batch_size}; allowed: 0 < rows < batch")
    ka, kb = jax.random.split(key)
    a, b = sample(spec_a, state_a, ka, na, grid), sample(spec_b, state_b, kb, batch_size - na, grid)
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y], 0), a, b)


class BufferFns(NamedTuple):
    """Jitted closures over one spec; insert/insert_sequence donate the state."""

    init: Any
    insert: Any
    insert_sequence: Any
    sample: Any


def make_buffer(spec: ReplaySpec) -> BufferFns:
    """jit(init(capacity=None)), jit(insert, donate state), jit(insert_sequence, donate),
    jit(sample(state, key, batch, grid=None), static batch)."""
    return BufferFns(
        init=jax.jit(lambda capacity=None: init(spec, capacity)),
        insert=jax.jit(lambda s, tr: insert(spec, s, tr), donate_argnums=0),
        insert_sequence=jax.jit(lambda s, tr: insert_sequence(spec, s, tr), donate_argnums=0),
        sample=jax.jit(lambda s, key, b, grid=None: sample(spec, s, key, b, grid), static_argnums=2),
    )
