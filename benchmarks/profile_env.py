"""Where one batched env-step's time goes: its parts timed apart, plus a profiler trace of whole steps.

Parts, each its own jitted program over the same N worlds (median of `--calls` timed calls):
  full step      `BatchedEnv.step_worlds` (physics + auto-reset + observation + render) on the same input
                 every call
  step loop      the jitted, donating `BatchedEnv.step` on its own output, as training and env_throughput
                 run it: each call's buffers are new (Warp's default graph mode replays a captured CUDA
                 graph only for buffer addresses it has seen)
  no reset       vmapped `Env.step` + render: the full step less the every-world reset computation
  reset only     vmapped `Env.reset` (IK + two forwards + observation), what `step_or_reset` adds
  physics        vmapped `Env.physics_step` (substeps with the controller), no observation
  mjx.step only  the same number of bare `mjx.step` calls, no controller (the same-run baseline for
                 `physics`: what the controller and the env's step add)
  render only    `Env.render_batch` (refit + render + unpack)
Then `--trace-calls` full steps under `jax.profiler.trace`; device events grouped by name (GPU kernels
on a GPU: Warp's kernels and XLA's fusions), as in profile_update.py.

  python benchmarks/profile_env.py --worlds 8192 --res 128 --device-tag h100
Writes benchmarks/results/profile_env_<tag>.json (atomically).
"""

from __future__ import annotations

import argparse
import glob
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
from _common import atomic_write_json, header, warp_captures  # noqa: E402
from mujoco import mjx  # noqa: E402
from profile_update import summarise_trace  # noqa: E402

from symmgrid_mjx.envs import BatchedEnv, EnvConfig, make_env  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def _time(fn: Callable[[], Any], calls: int) -> tuple[float, float, float | None]:
    """(compile+first-call s, median ms per call, Warp graph captures per timed call) of a no-argument
    jitted thunk (captures: None without warp)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    jax.block_until_ready(fn())
    times = []
    captures0 = warp_captures()
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    captures = warp_captures()
    return first, 1e3 * statistics.median(times), None if captures is None else (captures - captures0) / calls


def profile_parts(nworld: int, res: int, calls: int,
                  parts: tuple[str, ...]) -> tuple[dict[str, dict[str, float]], tuple]:
    """Timings of `parts`, and (the jitted full step, its args) for tracing."""
    cfg = EnvConfig(task="peg_insert", image_size=res)
    env = make_env(cfg, num_worlds=nworld)
    be = BatchedEnv(env)
    key = jax.random.PRNGKey(0)
    s0 = be.reset(key)
    keys = jax.random.split(key, nworld)
    act = jax.random.uniform(key, (nworld, env.action_size), minval=-1.0, maxval=1.0)
    d0 = s0.pipeline_state
    sub = env.config.substeps

    def bare(d):
        d = jax.lax.fori_loop(0, sub - 1, lambda i, d: mjx.step(env.mx_substep, d), d)
        return mjx.step(env.mx, d)

    jitted = {
        "full step": (jax.jit(be.step_worlds), (s0, act, keys)),
        "no reset": (jax.jit(lambda s, a: env.render_batch(jax.vmap(env.step)(
            s.replace(obs={"state": s.obs["state"]}), a).pipeline_state)), (s0, act)),
        "reset only": (jax.jit(jax.vmap(env.reset)), (keys,)),
        "physics": (jax.jit(jax.vmap(env.physics_step)), (d0, s0.info, act)),
        "mjx.step only": (jax.jit(jax.vmap(bare)), (d0,)),
        "render only": (jax.jit(lambda d: env.render_batch(d)[1]), (d0,)),
    }
    if "step loop" in parts:  # BatchedEnv.step on its own (donated) output, as a training loop runs it
        loop_state = [be.reset(key)]
        loop_i = [0]

        def step_loop() -> Any:
            loop_i[0] += 1
            loop_state[0] = be.step(loop_state[0], act, jax.random.fold_in(key, loop_i[0]))
            return loop_state[0].obs["state"]

        jitted["step loop"] = (step_loop, ())
    out = {}
    for name in parts:
        f, args = jitted[name]
        first, ms, captures = _time(lambda f=f, args=args: f(*args), calls)
        out[name] = {"ms": ms, "compile_s": first, "env_steps_per_s": nworld / ms * 1e3,
                     "warp_captures_per_call": captures}
        cap = "" if captures is None else f"; {captures:g} Warp graph captures per call"
        print(f"  {name:14s} {ms:8.2f} ms  ({nworld / ms * 1e3:,.0f} env-steps/s; first call {first:.1f} s{cap})",
              flush=True)
    return out, jitted["full step"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--calls", type=int, default=10, help="timed calls per part (median)")
    ap.add_argument("--trace-calls", type=int, default=3, help="full steps traced (0: no trace)")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--device-tag", default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.worlds < 1 or a.res < 8 or a.calls < 1 or a.trace_calls < 0:
        ap.error(f"--worlds {a.worlds} / --res {a.res} / --calls {a.calls} / --trace-calls {a.trace_calls}: "
                 "allowed: worlds >= 1, res >= 8, calls >= 1, trace-calls >= 0")
    tag = a.device_tag or jax.devices()[0].platform
    out = Path(a.out) if a.out else RESULTS / f"profile_env_{tag}.json"
    payload: dict[str, Any] = {**header("profile_env"), "nworld": a.worlds, "resolution": a.res,
                               "cameras": 2, "calls": a.calls}
    print(f"{a.worlds} worlds, 2 x {a.res}^2:", flush=True)
    parts, (full_step, full_args) = profile_parts(
        a.worlds, a.res, a.calls, ("full step", "step loop", "no reset", "reset only", "physics", "mjx.step only",
                                       "render only"))
    payload["parts"] = parts
    atomic_write_json(out, payload)
    parts["physics"]["ratio_vs_mjx_step_only"] = parts["physics"]["ms"] / parts["mjx.step only"]["ms"]
    atomic_write_json(out, payload)
    if a.trace_calls:
        f, args = full_step, full_args
        jax.block_until_ready(f(*args))
        logdir = tempfile.mkdtemp(prefix="profile_env_")
        with jax.profiler.trace(logdir, create_perfetto_trace=True):
            for _ in range(a.trace_calls):
                jax.block_until_ready(f(*args))
        files = glob.glob(f"{logdir}/**/*.trace.json.gz", recursive=True)
        payload["trace_calls"] = a.trace_calls
        payload["trace"] = summarise_trace(files[0], a.top) if files else {"error": f"no trace under {logdir}"}
        atomic_write_json(out, payload)
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
