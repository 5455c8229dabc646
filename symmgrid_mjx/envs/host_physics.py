"""MuJoCo C physics inside a jitted env step: `EnvConfig.impl="c"`.

Owns `HostPhysics`: `step(d)` (one `mj_step`) and `forward(d)` (`mj_forward`) on an `mjx.Data`, each
one `jax.pure_callback` into `mujoco.batch.Batch` (every world of the call on a thread pool). Jittable
and vmappable (`vmap_method="broadcast_all"`: a vmapped call hands the callback all worlds at once).
The env's controller, reward and observation stay in JAX, and cameras still render with `mjx.render`
(Warp), so only the substep itself leaves XLA.

Why: on a CPU, MJX-Warp launches MJWarp's kernels from Python on every call, a fixed cost per substep
at any world count, while MuJoCo C steps this scene in microseconds a world. On a GPU every call would
copy the state to the host and back: use "warp" there.

What a call carries: the integration state (`STATE_FIELDS`, float64 in C, float32 in `mjx.Data`, so it
is rounded to float32 between substeps) in, and that state plus the derived fields the env, its
tasks and the renderer read (`DERIVED_FIELDS`) out. As with `mjx.step`, derived fields describe the
state before the step. Every other `mjx.Data` field keeps the value it had (contacts are not copied
out). Results do not depend on the thread count or on how worlds are batched (`mujoco.batch`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import batch as mj_batch
from mujoco import mjx

STATE_FIELDS = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl", "mocap_pos", "mocap_quat")
DERIVED_FIELDS = (
    "qacc", "sensordata", "xpos", "xquat", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat",
    "cam_xpos", "cam_xmat", "subtree_com", "qfrc_bias", "qfrc_actuator", "qfrc_constraint",
)
IMPL_FIELDS = ("light_xpos", "light_xdir")  # under the Warp impl these live in `d._impl` (MJX-JAX's Data has none)


def _field(d: mjx.Data, name: str) -> jax.Array:
    return getattr(d._impl, name) if name in IMPL_FIELDS else getattr(d, name)


class HostPhysics:
    """`step`/`forward` for one MuJoCo model on the host (see module docstring)."""

    def __init__(self, m: mujoco.MjModel, nthread: int = 0) -> None:
        """`nthread` threads for the worlds of a call (0: every CPU)."""
        self.model = m
        self.nthread = nthread
        d = mujoco.MjData(m)
        self.inputs = tuple(f for f in STATE_FIELDS if np.size(getattr(d, f)))
        self.outputs = self.inputs + tuple(f for f in DERIVED_FIELDS + IMPL_FIELDS if np.size(getattr(d, f)))
        self._batches: dict[int, tuple[mj_batch.Batch, dict[str, np.ndarray]]] = {}
        self._lock = threading.Lock()

    def _batch(self, n: int) -> tuple[mj_batch.Batch, dict[str, np.ndarray]]:
        if n not in self._batches:  # a workspace per world count; all state is written on every call
            b = mj_batch.Batch(self.model, nsim=n, nthread=self.nthread)
            self._batches[n] = (b, {f: b.bind(f) for f in self.outputs})
        return self._batches[n]

    def _run(self, step: bool, outputs: tuple[str, ...], sizes: tuple[int, ...], packed: np.ndarray) -> np.ndarray:
        """The callback: `packed` (..., sum of the inputs' per-world sizes) float32, its leading dims the
        worlds (as vmap hands them over); returns (..., sum of the outputs' sizes) float32. One array each
        way: JAX's CPU callback costs about 20 us per array on top of ~0.5 ms a call."""
        lead = packed.shape[:-1]
        n = math.prod(lead)
        rows = np.asarray(packed, np.float64).reshape(n, -1)
        with self._lock:
            b, views = self._batch(n)
            at = 0
            for f, k in zip(self.inputs, sizes, strict=False):  # the inputs lead the outputs
                views[f][...] = rows[:, at : at + k].reshape(views[f].shape)
                at += k
            if step:
                b.step()
            else:
                b.forward()
            out = np.concatenate([views[f].reshape(n, -1) for f in outputs], axis=1, dtype=np.float32)
        return out.reshape(lead + out.shape[1:])

    def _call(self, d: mjx.Data, step: bool) -> mjx.Data:
        lead = d.qpos.shape[:-1]  # worlds batched in `d` itself (vmap adds its own at call time)
        outputs = tuple(f for f in self.outputs if f not in IMPL_FIELDS or hasattr(d._impl, f))
        fields = {f: _field(d, f) for f in outputs}
        shapes = {f: tuple(x.shape[len(lead) :]) for f, x in fields.items()}
        sizes = tuple(math.prod(shapes[f]) for f in outputs)
        packed = jnp.concatenate(
            [fields[f].reshape(lead + (-1,)).astype(jnp.float32) for f in self.inputs], axis=-1
        )
        out_type = jax.ShapeDtypeStruct(lead + (sum(sizes),), jnp.float32)
        out = jax.pure_callback(
            lambda a: self._run(step, outputs, sizes, a), out_type, packed, vmap_method="broadcast_all"
        )
        vals, at = {}, 0
        for f, k in zip(outputs, sizes, strict=True):
            vals[f] = out[..., at : at + k].reshape(lead + shapes[f]).astype(fields[f].dtype)
            at += k
        impl = {f: vals.pop(f) for f in IMPL_FIELDS if f in vals}
        if impl:
            vals["_impl"] = d._impl.replace(**impl)
        return d.replace(**vals)

    def step(self, d: mjx.Data) -> mjx.Data:
        """One `mj_step` of every world in `d` (as `mjx.step`)."""
        return self._call(d, step=True)

    def forward(self, d: mjx.Data) -> mjx.Data:
        """`mj_forward` of every world in `d` (as `mjx.forward`)."""
        return self._call(d, step=False)


class Physics(NamedTuple):
    """An env's physics on `mjx.Data`: `step` (as `mjx.step`) and `forward` (as `mjx.forward`)."""

    step: Callable[[mjx.Data], mjx.Data]
    forward: Callable[[mjx.Data], mjx.Data]


def physics_fns(impl: str, mx: Any, m: mujoco.MjModel, nthread: int = 0) -> Physics:
    """`Physics` for `impl`: MJX's on the put model `mx`, or MuJoCo C's on `m` for "c"."""
    if impl == "c":
        host = HostPhysics(m, nthread)
        return Physics(host.step, host.forward)
    return Physics(lambda d: mjx.step(mx, d), lambda d: mjx.forward(mx, d))
