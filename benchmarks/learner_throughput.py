"""RLPD learner throughput: critic updates/s at batch 256, two cameras, 10 critics, default encoder.

Modes (same agent, same batched DrQ augmentation):
  update    one jitted, donated `rlpd.update` call = U critic + U/ratio actor/temp updates (lax.scan; on
            XLA:CPU straight-line where lax.conv is in it, `rlpd.cpu_unrolls`; each row records which as
            `update_loop`)
  naive     one jitted update per Python call (U critic calls, then 1 actor call): the baseline
  sampling  (when `symmgrid_mjx.buffer` imports) `update`, and the call also draws the U 50/50 batches
            from on-device replay with K x K symmetric sampling (K = --K, 27)
  grid      --grid-runs R agents vmapped in one call, as a pre-study trains them (`symmgrid_mjx study`):
            each its own buffer and K (cycling through --grid-K) as data, the demo buffer shared, patch
            matmul convs (the trainer's lowering for vmapped runs); updates_per_s is the aggregate over
            the R runs. Its same-run baseline is the `sampling` row (one agent).
Rows vary the dtype, the conv trunk, the conv lowering (`training.programs.conv_lowering`: patches on a CPU
and for vmapped seeds)
and `--agent` override sets (the empty set is the baseline). Compile time is measured separately (lower +
compile); steady state is timed over whole calls after a warm-up, ending with block_until_ready. Needs only
jax, flax, optax and numpy (no mujoco/brax).

  python benchmarks/learner_throughput.py --device-tag h100
  python benchmarks/learner_throughput.py --quick            # CPU smoke run (a few minutes)
Writes benchmarks/results/learner_throughput_<device-tag>.json atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import os
import platform
import re
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import atomic_write_json, device_name  # noqa: E402

from symmgrid_mjx.agents import (  # noqa: E402
    AgentConfig,
    NetworkConfig,
    RLPDAgent,
    rlpd,
    update,
    update_actor,
    update_critic,
)
from symmgrid_mjx.agents import networks as nets  # noqa: E402

try:  # another engineer's module; optional here
    from symmgrid_mjx import buffer as _buffer
    from symmgrid_mjx import symmetry as _symmetry
except ImportError as e:  # e.g. no cv2 on the host
    _buffer = _symmetry = None
    _BUFFER_ERR = f"{type(e).__name__}: {e}"
else:
    _BUFFER_ERR = None

TRUNKS = tuple(nets.CONV_TRUNKS)  # NetworkConfig.conv_trunk values; "default" is the default encoder
LOWERINGS = nets.CONV_LOWERINGS
CAMERAS = ("wrist_1", "wrist_2")
STATE_DIM, ACTION_DIM = 19, 6


def device_tag() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return "cpu"
    m = re.search(r"(h100|h200|a100|l40s?|a10g?|v100|rtx ?\d{4}|gh200|b200)", d.device_kind.lower())
    return (m.group(1) if m else re.sub(r"[^a-z0-9]+", "_", d.device_kind.lower())).replace(" ", "")


def random_batches(u: int, b: int, res: int, seed: int = 0) -> dict[str, Any]:
    """U sub-batches in the buffer's sample format, generated on the device."""
    k = jax.random.split(jax.random.PRNGKey(seed), 8)

    def obs(k0: jax.Array, k1: jax.Array) -> dict[str, jax.Array]:
        cams = {c: jax.random.randint(kk, (u, b, res, res, 3), 0, 256, jnp.int32).astype(jnp.uint8)
                for c, kk in zip(CAMERAS, jax.random.split(k0, len(CAMERAS)), strict=True)}
        return {"state": jax.random.normal(k1, (u, b, STATE_DIM)), **cams}

    return {
        "observations": obs(k[0], k[1]),
        "next_observations": obs(k[2], k[3]),
        "actions": jax.random.uniform(k[4], (u, b, ACTION_DIM), minval=-1, maxval=1),
        "rewards": (jax.random.uniform(k[5], (u, b)) < 0.2).astype(jnp.float32),
        "masks": (jax.random.uniform(k[6], (u, b)) < 0.95).astype(jnp.float32),
    }


def make_config(dtype: str, ratio: int, overrides: dict[str, Any] | None = None) -> AgentConfig:
    """The benchmarked config (critic:actor ratio `ratio`); `overrides` as `parse_overrides` returns them."""
    net = {"action_dim": ACTION_DIM, "image_keys": CAMERAS, "compute_dtype": dtype}
    agent: dict[str, Any] = {"critic_actor_ratio": ratio}
    for k, v in (overrides or {}).items():
        if k.startswith("network."):
            net[k.removeprefix("network.")] = v
        else:
            agent[k] = v
    return AgentConfig(network=NetworkConfig(**net), **agent)


def make_agent(res: int, dtype: str, ratio: int, overrides: dict[str, Any] | None = None) -> RLPDAgent:
    """The benchmarked agent at resolution `res` (see `make_config`)."""
    cfg = make_config(dtype, ratio, overrides)
    example = jax.tree.map(lambda x: x[0, :1], random_batches(1, 1, res)["observations"])
    return RLPDAgent.create(cfg, example, jax.random.PRNGKey(0))


def _parse_value(default: Any, v: str) -> Any:
    if isinstance(default, bool):
        return v.lower() in ("1", "true")
    if isinstance(default, tuple):
        items = [x for x in v.split(",") if x]
        return tuple(int(x) for x in items) if all(x.lstrip("-").isdigit() for x in items) else tuple(items)
    if default is None:  # target_entropy
        return None if v == "None" else float(v)
    return type(default)(v)


def parse_overrides(spec: str) -> dict[str, Any]:
    """'network.conv_features=16,16;critic_actor_ratio=2' -> {"network.conv_features": (16, 16),
    "critic_actor_ratio": 2}, typed like the defaults. A NetworkConfig field may also be named without
    "network." (no AgentConfig field shares a name with one)."""
    agent_defaults, net_defaults, out = AgentConfig(), NetworkConfig(), {}
    net_names = {f.name for f in dataclasses.fields(NetworkConfig)}
    agent_names = {f.name for f in dataclasses.fields(AgentConfig)} - {"network"}
    for item in filter(None, spec.split(";")):
        k, v = item.split("=", 1)
        name = k.removeprefix("network.")
        if name in net_names and (k.startswith("network.") or name not in agent_names):
            out[f"network.{name}"] = _parse_value(getattr(net_defaults, name), v)
        elif k in agent_names:
            out[k] = _parse_value(getattr(agent_defaults, k), v)
        else:
            raise ValueError(f"override {k!r} is invalid; allowed: {', '.join(sorted(agent_names))}, "
                             f"network.<{'|'.join(sorted(net_names))}>")
    return out


def _block(tree: Any) -> None:
    jax.block_until_ready(tree)


def bench_update(agent: RLPDAgent, batches: dict, calls: int, warmup: int) -> dict[str, float]:
    u = int(batches["rewards"].shape[0])
    step = jax.jit(update, donate_argnums=0)
    t = time.perf_counter()
    compiled = step.lower(agent, batches).compile()
    compile_s = time.perf_counter() - t
    for _ in range(warmup):
        agent, info = compiled(agent, batches)
    _block(agent)
    t = time.perf_counter()
    for _ in range(calls):
        agent, info = compiled(agent, batches)
    _block((agent, info))
    dt = time.perf_counter() - t
    return {"compile_s": compile_s, "timed_s": dt, "critic_updates": calls * u,
            "updates_per_s": calls * u / dt,
            "actor_updates_per_s": calls * u / agent.config.critic_actor_ratio / dt,
            "critic_loss": float(info["critic_loss"])}


def bench_naive(agent: RLPDAgent, batches: dict, rounds: int, warmup: int) -> dict[str, float]:
    u = int(batches["rewards"].shape[0])
    subs = [jax.tree.map(lambda x, i=i: x[i], batches) for i in range(u)]
    crit = jax.jit(update_critic, donate_argnums=0)
    act = jax.jit(update_actor, donate_argnums=0)
    t = time.perf_counter()
    c_comp = crit.lower(agent, subs[0]).compile()
    a_comp = act.lower(agent, subs[0]).compile()
    compile_s = time.perf_counter() - t

    def one_round(a: RLPDAgent) -> RLPDAgent:
        for s in subs:
            a, _ = c_comp(a, s)
        a, _ = a_comp(a, subs[-1])
        return a

    for _ in range(warmup):
        agent = one_round(agent)
    _block(agent)
    t = time.perf_counter()
    for _ in range(rounds):
        agent = one_round(agent)
    _block(agent)
    dt = time.perf_counter() - t
    return {"compile_s": compile_s, "timed_s": dt, "critic_updates": rounds * u,
            "updates_per_s": rounds * u / dt, "actor_updates_per_s": rounds / dt}


def make_buffers(res: int, k: int, worlds: int, lane: int) -> tuple[Any, Any]:
    """A replay buffer (spec, state) filled with `lane` random steps of `worlds` worlds (K x K copies)."""
    layout = _symmetry.TransitionLayout.create(ego_keys=CAMERAS)
    sym = _symmetry.SymmetryConfig(K=k, width=0.30)
    spec = _buffer.ReplaySpec.create(layout, sym, worlds, worlds * lane, {c: (res, res, 3) for c in CAMERAS},
                                     ACTION_DIM, episode_length_hint=lane)
    r = np.random.default_rng(0)

    def obs() -> dict[str, np.ndarray]:
        o = {"state": r.normal(size=(lane, worlds, STATE_DIM)).astype(np.float32) * 0.02}
        o.update({c: r.integers(0, 256, (lane, worlds, res, res, 3), dtype=np.uint8) for c in CAMERAS})
        return o

    reset = np.zeros((lane, worlds, 7), np.float32)
    reset[..., :3] = (0.59, 0.08, 0.19)
    reset[..., 3] = 1.0  # quaternion xyzw facing down: x = 1
    seq = {"observations": obs(), "next_observations": obs(),
           "actions": r.uniform(-1, 1, (lane, worlds, ACTION_DIM)).astype(np.float32),
           "rewards": np.zeros((lane, worlds), np.float32), "masks": np.ones((lane, worlds), np.float32),
           "dones": np.zeros((lane, worlds), bool), "reset_pose": reset}
    fns = _buffer.make_buffer(spec)
    state = fns.insert_sequence(fns.init(), seq)
    return spec, state


def _timed_calls(step: Any, agent: Any, args: tuple, calls: int, warmup: int) -> tuple[Any, float, float]:
    """jit(step(agent, *args, key)) donating the agent: (agent, compile s, seconds of `calls` timed calls after
    `warmup` untimed ones), each call with a fresh key."""
    jstep = jax.jit(step, donate_argnums=0)
    key = jax.random.PRNGKey(1)
    t = time.perf_counter()
    compiled = jstep.lower(agent, *args, key).compile()
    compile_s = time.perf_counter() - t
    for i in range(warmup):
        agent, info = compiled(agent, *args, jax.random.fold_in(key, i))
    _block(agent)
    keys = [jax.random.fold_in(key, 1000 + i) for i in range(calls)]
    t = time.perf_counter()
    for kk in keys:
        agent, info = compiled(agent, *args, kk)
    _block((agent, info))
    return agent, compile_s, time.perf_counter() - t


def bench_sampling(
    agent: RLPDAgent, res: int, batch: int, u: int, k: int, calls: int, warmup: int, worlds: int, lane: int
) -> dict[str, float]:
    spec, state = make_buffers(res, k, worlds, lane)

    def step(a: RLPDAgent, online: Any, demo: Any, key: jax.Array) -> tuple[RLPDAgent, Any]:
        keys = jax.random.split(key, u)
        batches = jax.vmap(lambda kk: _buffer.sample_mixed(spec, online, spec, demo, kk, batch))(keys)
        return update(a, batches)

    agent, compile_s, dt = _timed_calls(step, agent, (state, state), calls, warmup)
    return {"compile_s": compile_s, "timed_s": dt, "critic_updates": calls * u,
            "updates_per_s": calls * u / dt,
            "actor_updates_per_s": calls * u / agent.config.critic_actor_ratio / dt,
            "buffer_real_transitions": spec.capacity}


def bench_grid(cfg: AgentConfig, res: int, batch: int, u: int, ks: list[int], runs: int, calls: int,
               warmup: int, lane: int) -> dict[str, Any]:
    """R = `runs` agents and buffers vmapped, K per run as data (`ks` cycled), one shared demo buffer."""
    spec, demo = make_buffers(res, max(ks), 1, lane)
    online = jax.tree.map(lambda x: jnp.tile(x[None], (runs,) + (1,) * x.ndim), demo)  # R distinct buffers
    grid = _symmetry.GridParams(K=jnp.asarray([ks[i % len(ks)] for i in range(runs)], jnp.int32),
                                width=jnp.full((runs,), 0.30, jnp.float32))
    example = jax.tree.map(lambda x: x[0, :1], random_batches(1, 1, res)["observations"])
    agents = jax.vmap(lambda k: RLPDAgent.create(cfg, example, k))(jax.random.split(jax.random.PRNGKey(0), runs))

    def one(a: RLPDAgent, on: Any, g: Any, key: jax.Array) -> tuple[RLPDAgent, Any]:
        keys = jax.random.split(key, u)
        batches = jax.vmap(lambda kk: _buffer.sample_mixed(spec, on, spec, demo, kk, batch, grid=g))(keys)
        return update(a, batches)

    def step(a: RLPDAgent, on: Any, g: Any, key: jax.Array) -> tuple[RLPDAgent, Any]:
        return jax.vmap(one)(a, on, g, jax.random.split(key, runs))

    agents, compile_s, dt = _timed_calls(step, agents, (online, grid), calls, warmup)
    return {"compile_s": compile_s, "timed_s": dt, "critic_updates": calls * u * runs, "runs": runs,
            "grid_K": [ks[i % len(ks)] for i in range(runs)], "updates_per_s": calls * u * runs / dt,
            "updates_per_s_per_run": calls * u / dt, "buffer_real_transitions_per_run": spec.capacity}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device-tag", default=None, help="suffix of the JSON name (default: detected)")
    p.add_argument("--quick", action="store_true", help="few iterations (CPU smoke run)")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--utd", type=int, default=4, help="critic updates per jitted call (U)")
    p.add_argument("--ratio", type=int, default=None,
                   help="critic updates per actor update (default: U; SERL's is 4); must divide U")
    p.add_argument("--resolutions", default="128,64")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--conv-lowering", default="xla",
                   help=f"comma list of {', '.join(LOWERINGS)} (NetworkConfig.conv_lowering: the trainer uses "
                        "patches on a CPU and for seeds vmapped together; same function)")
    p.add_argument("--trunks", default="default", help=f"comma list of conv-trunk variants: {', '.join(TRUNKS)}")
    p.add_argument("--agent", default="",
                   help="'|'-separated override sets, one row set each, e.g. '|critic_actor_ratio=2;"
                        "network.conv_features=16,16,16,16' (the empty set = the baseline)")
    p.add_argument("--K", type=int, default=27, help="grid size for the sampling rows")
    p.add_argument("--calls", type=int, default=None, help="timed update calls per row")
    p.add_argument("--grid-runs", default="0", help="comma list of run counts R for the grid mode (0: no grid rows)")
    p.add_argument("--grid-K", default="1,3,9,27", help="K values the grid's runs cycle through")
    p.add_argument("--modes", default=None,
                   help="comma list of update (one rlpd.update call), naive (one update per call), sampling "
                        "(K x K buffer sampling inside the call); default all, with --quick bf16 rows update only")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    for flag, value, allowed in (("--trunks", a.trunks, TRUNKS), ("--conv-lowering", a.conv_lowering, LOWERINGS)):
        bad = [t for t in value.split(",") if t not in allowed]
        if bad:
            p.error(f"{flag} {','.join(bad)} is invalid; allowed: {', '.join(allowed)}")
    try:
        override_sets = [(ov, parse_overrides(ov)) for ov in a.agent.split("|")]
    except ValueError as e:
        p.error(str(e))
    ratio = a.ratio or a.utd
    if ratio < 1 or a.utd % ratio:
        p.error(f"--ratio {ratio} invalid; allowed: a divisor of --utd {a.utd}")
    variants = []  # (dtype, override string, overrides): every config is validated before the first row
    for dtype in a.dtypes.split(","):
        for trunk in a.trunks.split(","):
            for low in a.conv_lowering.split(","):
                for ov, overrides in override_sets:
                    overrides = {"network.conv_trunk": trunk, "network.conv_lowering": low, **overrides}
                    try:
                        cfg = make_config(dtype, ratio, overrides)
                    except ValueError as e:
                        p.error(f"--agent {ov!r} with trunk {trunk}, lowering {low}: {e}")
                    if a.utd % cfg.critic_actor_ratio:
                        p.error(f"--agent {ov!r}: critic_actor_ratio must divide --utd {a.utd}")
                    variants.append((dtype, ov, overrides))
    tag = a.device_tag or device_tag()
    quick_cpu = a.quick
    calls = a.calls or (1 if quick_cpu else 50)
    warmup = 0 if quick_cpu else 3  # compile is separate (lower + compile); quick skips the warm-up call
    naive_rounds = calls
    worlds, lane = (16, 8) if quick_cpu else (64, 32)
    grid_runs = [int(x) for x in a.grid_runs.split(",") if int(x) > 0]
    grid_ks = [int(x) for x in a.grid_K.split(",")]
    modes = (a.modes or "update,naive,sampling" + (",grid" if grid_runs else "")).split(",")
    if any(m not in ("update", "naive", "sampling", "grid") for m in modes):
        p.error(f"--modes {a.modes} is invalid; allowed: update, naive, sampling, grid")
    if "grid" in modes and not grid_runs:
        p.error("--modes grid needs --grid-runs R (R > 0)")
    sampling = _buffer is not None
    rows: list[dict[str, Any]] = []
    baselines: set[tuple[int, str]] = set()
    dev = jax.devices()[0]
    _write = functools.partial(_write_payload, a, argv, tag, quick_cpu, dev)
    print(f"device {dev.platform}:{dev.device_kind} tag={tag} batch={a.batch} U={a.utd} calls={calls}",
          flush=True)
    for res in (int(r) for r in a.resolutions.split(",")):
        batches = random_batches(a.utd, a.batch, res)
        for dtype, ov, overrides in variants:
            cfg = make_config(dtype, ratio, overrides)
            net = cfg.network
            trunk, low = net.conv_trunk, net.conv_lowering
            base = {"batch": a.batch, "cameras": len(CAMERAS), "resolution": res, "dtype": dtype,
                    "num_critics": cfg.num_critics, "encoder": net.encoder, "trunk": trunk,
                    "conv_layers": [list(x) for x in net.conv_layers], "utd": a.utd,
                    "critic_actor_ratio": cfg.critic_actor_ratio, "conv_lowering": low, "agent_overrides": ov,
                    "update_loop": "unroll" if rlpd.cpu_unrolls(cfg) else "scan"}
            for mode in modes:
                if (mode in ("sampling", "grid") and not sampling) or (quick_cpu and not a.modes and dtype != "float32"
                                                                      and mode != "update"):
                    continue
                if mode == "grid":
                    for runs in grid_runs:
                        gcfg = make_config(dtype, ratio, {**overrides, "network.conv_lowering": "patches"})
                        m = bench_grid(gcfg, res, a.batch, a.utd, grid_ks, runs, calls, warmup, worlds * lane)
                        r = {**base, "conv_lowering": "patches", "mode": "grid", "K": max(grid_ks),
                             "sampling_included": True, **m}
                        rows.append(r)
                        print(f"  {res:>3}^2 {dtype:<8} {trunk:<8} patches  {ov or '-':<12} grid R={runs:<4} "
                              f"{r['updates_per_s']:9.2f} critic upd/s aggregate"
                              f"  (compile {r['compile_s']:.1f} s, timed {r['timed_s']:.2f} s)", flush=True)
                        _write(rows)
                    continue
                agent = make_agent(res, dtype, ratio, overrides)  # fresh per row: the calls donate it
                k = a.K if mode == "sampling" else None
                if mode == "sampling":
                    m = bench_sampling(agent, res, a.batch, a.utd, a.K, calls, warmup, worlds, lane)
                elif mode == "naive":
                    m = bench_naive(agent, batches, naive_rounds, warmup)
                else:
                    m = bench_update(agent, batches, calls, warmup)
                r = {**base, "mode": mode, "K": k, "sampling_included": k is not None, **m}
                if not ov and (res, dtype) not in baselines:  # report.py compares the group's rows with this one
                    baselines.add((res, dtype))
                    r["baseline"] = True
                rows.append(r)
                print(f"  {res:>3}^2 {dtype:<8} {trunk:<8} {low:<8} {ov or '-':<12} {mode:<8} K={k!s:<4} "
                      f"{r['updates_per_s']:9.2f} critic upd/s"
                      f"  (compile {r['compile_s']:.1f} s, timed {r['timed_s']:.2f} s)", flush=True)
                _write(rows)  # after every row: a run cut short keeps what it measured
                del agent
        del batches
    _write(rows)
    return 0


def _write_payload(a: argparse.Namespace, argv: list[str] | None, tag: str, quick_cpu: bool, dev: Any,
                   rows: list[dict[str, Any]]) -> None:
    payload = {
        "benchmark": "learner_throughput",
        "device": device_name(),
        "device_tag": tag,
        "num_devices": jax.device_count(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "jax": jax.__version__,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "quick": quick_cpu,
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "notes": ("updates_per_s = critic updates per second (batch rows each); update: U critic + U/ratio "
                  "actor updates per jitted call; naive: one jitted update per Python call; sampling rows also draw "
                  "the U 50/50 batches with K x K symmetric sampling inside the call"),
        "sampling_available": _buffer is not None,
        "sampling_unavailable_reason": _BUFFER_ERR,
        "rows": rows,
    }
    out = Path(a.out) if a.out else ROOT / "benchmarks" / "results" / f"learner_throughput_{tag}.json"
    atomic_write_json(out, payload)


if __name__ == "__main__":
    raise SystemExit(main())
