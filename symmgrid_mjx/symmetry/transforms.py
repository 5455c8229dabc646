"""Transition transforms: a task's declared layout and the pure functions that make copy k of it.

Owns: `TransitionLayout` (which state entries are positions, which image keys are ego/exocentric and
each exocentric camera's plane->pixel M), frame conversions between the reset-relative frame and the
robot base plane, the out-of-box test, copy drawing (keep / mask / resample) and `apply_copy`, which
translates the state and warps the exocentric images of obs and next_obs with the same copy. All of it
is jax.numpy, shape-polymorphic over leading batch axes, and meant to run inside the learner's jit.
The grid (K, width) is data (`GridParams`, default: the config's), so one compiled program serves runs
with different grids vmapped together; the config fixes only what needs a static shape (K_max for
"resample") and the layout's M matrices are host constants.

Frames: `state` tcp xyz is relative to the reset pose (rel = R_reset^T (p - p_reset)). A relative
translation d_rel is the base displacement d_base = R_reset d_rel and vice versa. The exocentric warp
always uses the world-plane displacement D = d_base[:2]; H(D)^-1 is built per sample on device for
either frame (a rank-1 3x3 update, negligible next to the warp, and exactly I at D = 0).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from symmgrid_mjx.robot import serl
from symmgrid_mjx.symmetry.grid import Frame, GridParams, SymmetryConfig, copy_translation, grid_params
from symmgrid_mjx.symmetry.homography import inverse_shift_homographies, warp_images

Obs = Mapping[str, jnp.ndarray]


@dataclasses.dataclass(frozen=True)
class PositionEntry:
    """State indices of one position; `frame` "relative" = reset-relative (like SERL's tcp_pose),
    "base" = absolute robot base frame (e.g. an observed target or object position). z is optional."""

    x: int
    y: int
    z: int | None = None
    frame: Frame = "relative"


TCP_POSITION = PositionEntry(serl.TCP_X_INDEX, serl.TCP_Y_INDEX, serl.TCP_X_INDEX + 2, "relative")


def _m_tuple(m: Any, key: str) -> tuple[float, ...]:
    a = np.asarray(m, np.float64)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)) or abs(np.linalg.det(a)) < 1e-12:
        raise ValueError(f"homography for {key!r} (shape {a.shape}) is invalid; allowed: invertible 3x3")
    return tuple(float(v) for v in a.ravel())


@dataclasses.dataclass(frozen=True)
class TransitionLayout:
    """What a task's observation holds, for the symmetry operator. Hashable (static under jit).

    Build with `TransitionLayout.create`. `tcp` is the end-effector position (used for the box test);
    `extra_positions` are translated the same way (relative geometry preserved). Egocentric keys are
    left unchanged; each exocentric key is warped with its M (plane xy in the base frame -> pixels at
    the learning resolution).
    """

    ego_keys: tuple[str, ...] = ()
    exo_keys: tuple[str, ...] = ()
    exo_homographies: tuple[tuple[float, ...], ...] = ()
    tcp: PositionEntry = TCP_POSITION
    extra_positions: tuple[PositionEntry, ...] = ()
    state_key: str = "state"
    state_dim: int = serl.STATE_DIM

    @classmethod
    def create(
        cls,
        ego_keys: Sequence[str] = (),
        exo: Mapping[str, Any] | None = None,
        extra_positions: Sequence[PositionEntry | tuple[int, int]] = (),
        tcp: PositionEntry = TCP_POSITION,
        state_key: str = "state",
        state_dim: int = serl.STATE_DIM,
    ) -> TransitionLayout:
        """extra_positions: PositionEntry or (x_idx, y_idx) pairs (taken as absolute base-frame xy)."""
        exo = dict(exo or {})
        extras = tuple(
            p if isinstance(p, PositionEntry) else PositionEntry(int(p[0]), int(p[1]), None, "base")
            for p in extra_positions
        )
        return cls(
            ego_keys=tuple(ego_keys),
            exo_keys=tuple(exo),
            exo_homographies=tuple(_m_tuple(m, k) for k, m in exo.items()),
            tcp=tcp,
            extra_positions=extras,
            state_key=state_key,
            state_dim=state_dim,
        )

    @classmethod
    def from_task(
        cls, task: serl.TaskParams, exo_homographies: Mapping[str, Any] | None = None, **kw: Any
    ) -> TransitionLayout:
        """Cameras split by SERL's naming (wrist* = egocentric); every exocentric camera needs its M."""
        exo_homographies = dict(exo_homographies or {})
        missing = [c for c in task.exocentric_cameras if c not in exo_homographies]
        if missing:
            raise ValueError(f"exocentric cameras {missing} of {task.name!r} need a homography M")
        exo = {c: exo_homographies[c] for c in task.exocentric_cameras}
        return cls.create(ego_keys=task.egocentric_cameras, exo=exo, **kw)

    def __post_init__(self) -> None:
        if set(self.ego_keys) & set(self.exo_keys):
            raise ValueError(f"keys {sorted(set(self.ego_keys) & set(self.exo_keys))} are both ego and exo")
        if self.state_key in self.ego_keys + self.exo_keys:
            raise ValueError(f"state_key={self.state_key!r} is also an image key; allowed: distinct keys")
        if len(self.exo_homographies) != len(self.exo_keys):
            raise ValueError(f"{len(self.exo_keys)} exo keys but {len(self.exo_homographies)} homographies")
        idx = []
        for p in (self.tcp,) + self.extra_positions:
            if p.frame not in ("relative", "base"):
                raise ValueError(f"position frame={p.frame!r} is invalid; allowed: relative, base")
            idx += [i for i in (p.x, p.y, p.z) if i is not None]
        bad = [i for i in idx if not 0 <= i < self.state_dim]
        if bad:
            raise ValueError(f"state indices {bad} are invalid; allowed: 0 <= index < {self.state_dim}")
        if len(set(idx)) != len(idx):
            raise ValueError(f"state indices {idx} repeat; allowed: each entry in at most one position")

    @property
    def image_keys(self) -> tuple[str, ...]:
        return self.ego_keys + self.exo_keys

    def homography(self, key: str) -> np.ndarray:
        return np.asarray(self.exo_homographies[self.exo_keys.index(key)], np.float64).reshape(3, 3)


# ------------------------------------------------------------------------------------------------
# Frame conversions (jnp, batched over leading axes).


def reset_rotation(reset_pose: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) rotation of the reset pose [x, y, z, qx, qy, qz, qw] (base frame)."""
    return serl.quat_xyzw_to_mat(jnp.asarray(reset_pose)[..., 3:7])


def _mv(m: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """m @ v for (..., 3, 3) x (..., 3) as exact f32 elementwise sums (GPU matmuls would take TF32)."""
    return jnp.sum(m * v[..., None, :], axis=-1)


def relative_to_base(d_rel: jnp.ndarray, reset_pose: jnp.ndarray) -> jnp.ndarray:
    """Base-frame displacement R_reset @ d_rel for a reset-relative displacement d_rel (..., 3)."""
    return _mv(reset_rotation(reset_pose), d_rel)


def base_to_relative(d_base: jnp.ndarray, reset_pose: jnp.ndarray) -> jnp.ndarray:
    """Reset-relative displacement R_reset^T @ d_base for a base displacement d_base (..., 3)."""
    return _mv(jnp.swapaxes(reset_rotation(reset_pose), -1, -2), d_base)


def homography_in_reset_frame(m: np.ndarray, reset_pose: np.ndarray) -> np.ndarray:
    """Host: M expressed on reset-relative xy (what a reference-style calibration 'in the relative
    frame' holds): base xy = p_reset_xy + R_reset[:2, :2] rel_xy, exact when the reset z axis is
    vertical. Our pipeline keeps M on base xy and converts displacements instead."""
    r = np.asarray(reset_rotation(np.asarray(reset_pose, np.float32)), np.float64)
    a = np.array([[r[0, 0], r[0, 1], reset_pose[0]], [r[1, 0], r[1, 1], reset_pose[1]], [0, 0, 1.0]])
    out = np.asarray(m, np.float64) @ a
    return out / out[2, 2]


def copy_displacements(
    config: SymmetryConfig, t: jnp.ndarray, reset_pose: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(d_rel, d_base), each (..., 3), for grid translations t (..., 2) applied in `config.frame`."""
    t3 = jnp.concatenate([t, jnp.zeros_like(t[..., :1])], -1)
    if config.frame == "relative":
        return t3, relative_to_base(t3, reset_pose)
    return base_to_relative(t3, reset_pose), t3


def translate_state(
    layout: TransitionLayout, state: jnp.ndarray, d_rel: jnp.ndarray, d_base: jnp.ndarray
) -> jnp.ndarray:
    """Add the displacement (in each position's own frame) to every declared position."""
    state = jnp.asarray(state)
    for p in (layout.tcp,) + layout.extra_positions:
        d = d_rel if p.frame == "relative" else d_base
        for axis, i in enumerate((p.x, p.y, p.z)):
            if i is not None:
                state = state.at[..., i].add(d[..., axis].astype(state.dtype))
    return state


def tcp_box_xy(
    config: SymmetryConfig, layout: TransitionLayout, state: jnp.ndarray, reset_pose: jnp.ndarray
) -> jnp.ndarray:
    """The TCP xy that the box bounds refer to (`config.box_frame`), (..., 2)."""
    tcp = layout.tcp
    xy = jnp.stack([state[..., tcp.x], state[..., tcp.y]], -1)
    if config.box_frame == tcp.frame:
        return xy
    if tcp.z is None:
        raise ValueError(f"box_frame={config.box_frame!r} with a {tcp.frame} tcp needs tcp.z; allowed: set z")
    xyz = jnp.stack([state[..., tcp.x], state[..., tcp.y], state[..., tcp.z]], -1)
    r = reset_rotation(reset_pose)
    if tcp.frame == "relative":  # p = p_reset + R rel
        return reset_pose[..., :2] + _mv(r, xyz)[..., :2]
    return _mv(jnp.swapaxes(r, -1, -2), xyz - reset_pose[..., :3])[..., :2]


def _box_delta(config: SymmetryConfig, d_rel: jnp.ndarray, d_base: jnp.ndarray) -> jnp.ndarray:
    # The box-frame xy moves by the displacement expressed in the box frame (both frames are affine).
    return (d_rel if config.box_frame == "relative" else d_base)[..., :2]


def _inside(config: SymmetryConfig, xy: jnp.ndarray) -> jnp.ndarray:
    lo, hi = jnp.asarray(config.box_low, xy.dtype), jnp.asarray(config.box_high, xy.dtype)
    return jnp.all((xy >= lo) & (xy <= hi), -1)


def _grid(config: SymmetryConfig, grid: GridParams | None, batch: tuple[int, ...]) -> GridParams:
    """The grid as int32/float32 arrays broadcast to the sample batch shape."""
    g = grid_params(config) if grid is None else grid
    return GridParams(jnp.broadcast_to(jnp.asarray(g.K, jnp.int32), batch),
                      jnp.broadcast_to(jnp.asarray(g.width, jnp.float32), batch))


def draw_copies(
    config: SymmetryConfig,
    layout: TransitionLayout,
    key: jax.Array,
    state: jnp.ndarray,
    next_state: jnp.ndarray,
    reset_pose: jnp.ndarray,
    grid: GridParams | None = None,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Draw copy indices k (...,) int32 per `config.out_of_box`; returns (k, copy_valid float32).

    grid: K and width as data (default `grid_params(config)`), scalars or broadcastable to the batch
    shape. A copy is in the box when the translated TCP of both obs and next_obs is. "keep": k uniform
    in [0, K^2), valid = 1. "mask": k uniform, valid = in-box. "resample": k uniform over that
    transition's in-box copies; k = -1 (the untranslated original, valid = 0) where none is. "resample"
    tests config.K^2 candidates (a static shape), so it needs grid.K <= config.K; under jit this is not
    checked, and copies with index >= config.K^2 would never be drawn.
    """
    state, next_state, reset_pose = jnp.asarray(state), jnp.asarray(next_state), jnp.asarray(reset_pose)
    batch = state.shape[:-1]
    g = _grid(config, grid, batch)
    n = g.K * g.K
    if config.out_of_box == "keep":
        return jax.random.randint(key, batch, 0, n, jnp.int32), jnp.ones(batch, jnp.float32)
    xy0 = tcp_box_xy(config, layout, state, reset_pose)
    xy1 = tcp_box_xy(config, layout, next_state, reset_pose)
    if config.out_of_box == "mask":
        k = jax.random.randint(key, batch, 0, n, jnp.int32)
        d_rel, d_base = copy_displacements(config, copy_translation(g, k), reset_pose)
        delta = _box_delta(config, d_rel, d_base)
        ok = _inside(config, xy0 + delta) & _inside(config, xy1 + delta)
        return k, ok.astype(jnp.float32)
    # resample: test all K_max^2 candidates of each transition (cheap: B x K_max^2 x 2); those with
    # index >= K^2 are not copies of this grid. Then draw uniformly among the in-box ones.
    cand = jnp.arange(config.num_copies, dtype=jnp.int32)
    g1 = GridParams(g.K[..., None], g.width[..., None])
    t = copy_translation(g1, cand)  # (..., K_max^2, 2)
    d_rel, d_base = copy_displacements(config, t, reset_pose[..., None, :])
    delta = _box_delta(config, d_rel, d_base)
    ok = _inside(config, xy0[..., None, :] + delta) & _inside(config, xy1[..., None, :] + delta)
    ok = ok & (cand < n[..., None])
    k = jax.random.categorical(key, jnp.where(ok, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)
    anyok = jnp.any(ok, -1)
    return jnp.where(anyok, k, -1), anyok.astype(jnp.float32)


def apply_copy(
    config: SymmetryConfig,
    layout: TransitionLayout,
    obs: Obs,
    next_obs: Obs,
    reset_pose: jnp.ndarray,
    k: jnp.ndarray,
    grid: GridParams | None = None,
) -> tuple[dict[str, jnp.ndarray], dict[str, jnp.ndarray]]:
    """Copy k of (obs, next_obs): positions translated, exocentric images warped, same k for both.

    Leading axes of every leaf must match k's shape; k = -1 means the untranslated original. grid: K
    and width as data (default `grid_params(config)`), scalars or broadcastable to k's shape. Keys not
    declared in the layout pass through unchanged; declared image keys may be absent. The untranslated
    copy (K = 1, the centre of an odd grid, k = -1) has displacement exactly 0 and an identity warp
    that reproduces the images bit-exactly, so K = 1 is a plain buffer.
    """
    obs, next_obs = dict(obs), dict(next_obs)
    k, reset_pose = jnp.asarray(k, jnp.int32), jnp.asarray(reset_pose)
    g = _grid(config, grid, k.shape)
    orig = (k < 0)[..., None]
    t = copy_translation(g, jnp.clip(k, 0, g.K * g.K - 1))
    t = jnp.where(orig, 0.0, t)
    d_rel, d_base = copy_displacements(config, t, reset_pose)
    sk = layout.state_key
    obs[sk] = translate_state(layout, obs[sk], d_rel, d_base)
    next_obs[sk] = translate_state(layout, next_obs[sk], d_rel, d_base)
    for key in layout.exo_keys:
        if key not in obs:  # a state-only call (e.g. tests, box checks)
            continue
        hinv = inverse_shift_homographies(layout.homography(key), d_base[..., :2])
        # one warp call for obs and next_obs
        both = jnp.stack([jnp.asarray(obs[key]), jnp.asarray(next_obs[key])], 0)
        warped = warp_images(both, jnp.broadcast_to(hinv, (2,) + hinv.shape))
        obs[key], next_obs[key] = warped[0], warped[1]
    return obs, next_obs
