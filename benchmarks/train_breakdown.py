"""Where a training call's wall-clock goes, for 1 seed and for S vmapped seeds, in the same run.

For each seed count, builds the real `training.programs.Trainer` (the jitted, donated call the CLI runs)
and times, per call of `iters_per_call` iterations:
- `train`: the full call (act, env step + render, insert, U updates per iteration per seed);
- `collect`: the same call without updates (act at random, env step + render, insert);
- `updates`: only the updates of one call (sampling with the symmetry + `rlpd.update`, vmapped over
  seeds), jitted apart on the state the buffers hold after filling;
- `eval`: one evaluation round (one deterministic episode per world).
`per_seed_update_ms` = (train - collect) / (seeds x updates per call): what a seed-update costs inside
training, to set against `updates_ms` and against one seed. Compile times are reported apart.

  python benchmarks/train_breakdown.py --seeds 1,3 --num-worlds 32 --image-size 64 --device-tag h200
Writes benchmarks/results/train_breakdown_<tag>.json (atomically, after each seed count); nothing else.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import atomic_write_json, header  # noqa: E402

from symmgrid_mjx.agents import rlpd  # noqa: E402
from symmgrid_mjx.agents.networks import COMPUTE_DTYPES  # noqa: E402
from symmgrid_mjx.training import programs  # noqa: E402
from symmgrid_mjx.training.config import resolve_profile  # noqa: E402


def _timed(fn: Any, calls: int) -> tuple[float, list[float]]:
    """(first call s, the next `calls` in s); `fn()` returns something to block on."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, times


def _fake_episode(setup: programs.Setup, steps: int = 100) -> dict[str, Any]:
    """A demo-format episode of random values (only the timing matters here)."""
    rng = np.random.default_rng(0)
    spec = setup.demo_spec
    obs = {spec.layout.state_key: rng.normal(size=(steps, spec.state_dim)).astype(np.float32)}
    for k, shape, _ in spec.image_shapes:
        obs[k] = rng.integers(0, 255, size=(steps, *shape), dtype=np.uint8)
    return {"observations": obs, "next_observations": obs, "reset_pose": np.tile([0.5, 0, 0.2, 1, 0, 0, 0], (steps, 1)),
            "actions": rng.uniform(-1, 1, (steps, spec.action_dim)).astype(np.float32),
            "rewards": np.zeros(steps, np.float32), "masks": np.ones(steps, np.float32), "dones": np.zeros(steps, bool)}


def bench(overrides: dict[str, Any], seeds: int, calls: int) -> dict[str, Any]:
    cfg = resolve_profile({**overrides, "run.num_seeds": seeds, "run.learning_starts": 0}, jax.default_backend())
    run = cfg.run
    t0 = time.perf_counter()
    trainer = programs.Trainer(programs.make_setup(cfg))
    setup = trainer.setup
    ts = trainer.initial_state()
    demo = trainer.insert_demos(ts.demo, [_fake_episode(setup)] * 4)  # content is moot
    box = {"ts": ts.replace(demo=demo)}
    jax.block_until_ready(box["ts"])
    build_s = time.perf_counter() - t0

    def collect():
        box["ts"], info = trainer.collect(box["ts"])
        return info

    def train():
        box["ts"], info = trainer.train(box["ts"])
        return info

    collect_first, collect_t = _timed(collect, max(calls, -(-run.batch_size // (run.num_worlds * run.iters_per_call))))
    train_first, train_t = _timed(train, calls)

    def updates_only(ts: programs.TrainState, key: jax.Array):
        def body(agent, k):
            keys = jax.random.split(k, seeds)
            agent, _, info = programs.seed_updates(setup, agent, ts.online, ts.demo, ts.grid, keys)
            return agent, info["critic_loss"]
        n = run.iters_per_call
        return rlpd.scan_loop(body, ts.agent, jax.random.split(key, n), n, setup.agent_cfg)

    upd = jax.jit(updates_only)
    keys = iter(jax.random.split(jax.random.PRNGKey(1), calls + 1))
    upd_first, upd_t = _timed(lambda: upd(box["ts"], next(keys)), calls)
    ekeys = jax.random.split(jax.random.PRNGKey(2), seeds)
    eval_first, eval_t = _timed(lambda: trainer.eval_call(box["ts"].agent, ekeys), max(1, calls // 2))
    med = statistics.median
    n_upd = seeds * run.updates_per_iter * run.iters_per_call
    train_ms, collect_ms, upd_ms = 1e3 * med(train_t), 1e3 * med(collect_t), 1e3 * med(upd_t)
    return {
        "seeds": seeds, "num_worlds": run.num_worlds, "image_size": cfg.env.image_size, "batch_size": run.batch_size,
        "updates_per_iter": run.updates_per_iter, "iters_per_call": run.iters_per_call, "K": cfg.symmetry.K,
        "conv_trunk": cfg.agent.network.conv_trunk, "compute_dtype": cfg.agent.network.compute_dtype,
        "impl": cfg.env.impl, "online_capacity": run.online_capacity,
        "build_s": build_s, "collect_first_s": collect_first, "train_first_s": train_first,
        "updates_first_s": upd_first, "eval_first_s": eval_first,
        "train_ms": train_ms, "collect_ms": collect_ms, "updates_ms": upd_ms, "eval_ms": 1e3 * med(eval_t),
        "env_steps_per_call": run.num_worlds * run.iters_per_call,
        "per_seed_update_ms": (train_ms - collect_ms) / n_upd,
        "per_seed_update_ms_updates_only": upd_ms / n_upd,
        "critic_updates_per_s_all_seeds": n_upd / (train_ms / 1e3),
        "trace_counts": dict(trainer.trace_counts),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,3", help="comma-separated seed counts (vmapped)")
    ap.add_argument("--num-worlds", type=int, default=None)
    ap.add_argument("--image-size", type=int, default=None)
    ap.add_argument("--updates-per-iter", type=int, default=None)
    ap.add_argument("--iters-per-call", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--online-capacity", type=int, default=None)
    ap.add_argument("--K", type=int, default=1)
    ap.add_argument("--compute-dtype", default=None, choices=COMPUTE_DTYPES)
    ap.add_argument("--impl", default=None, choices=("warp", "c"), help="the envs' physics (default: the profile's)")
    ap.add_argument("--calls", type=int, default=5, help="timed calls of each kind")
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    ap.add_argument("--out", default=None, help="JSON path (default results/train_breakdown_<tag>.json)")
    args = ap.parse_args()
    try:
        seed_counts = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds {args.seeds!r} is invalid; allowed: comma-separated positive integers")
    if any(s < 1 for s in seed_counts):
        ap.error(f"--seeds {args.seeds!r} is invalid; allowed: comma-separated positive integers")
    paths = {"num_worlds": "run.num_worlds", "image_size": "env.image_size", "updates_per_iter": "run.updates_per_iter",
             "iters_per_call": "run.iters_per_call", "batch_size": "run.batch_size",
             "online_capacity": "run.online_capacity", "K": "symmetry.K",
             "compute_dtype": "agent.network.compute_dtype", "impl": "env.impl"}
    overrides = {path: getattr(args, n) for n, path in paths.items() if getattr(args, n) is not None}
    tag = args.device_tag or jax.devices()[0].platform
    out = Path(args.out) if args.out else ROOT / "benchmarks" / "results" / f"train_breakdown_{tag}.json"
    rows: list[dict[str, Any]] = []
    for s in seed_counts:
        rows.append(bench(overrides, s, args.calls))
        print({k: round(v, 2) if isinstance(v, float) else v for k, v in rows[-1].items()}, flush=True)
        base = rows[0]
        for r in rows:
            r["per_seed_update_vs_first"] = r["per_seed_update_ms"] / base["per_seed_update_ms"]
        atomic_write_json(out, {**header("train_breakdown"), "overrides": overrides, "rows": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
