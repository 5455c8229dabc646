"""Where the time of one RLPD update goes: a jax.profiler trace of scanned update calls, summarised.

Traces `--calls` jitted calls of `update` (U critic + U/ratio actor updates; lax.scan, straight-line on
XLA:CPU with lax.conv) with the perfetto trace enabled, then reads the trace's JSON (trace.json.gz) and groups
the device events (GPU kernels on GPU; XLA ops on CPU) by name. Writes
benchmarks/results/profile_update_<tag>.json with the wall time per critic update, the summed event time per
update, and the top events with their share.
Needs only jax, flax, optax and numpy.

  python benchmarks/profile_update.py --res 128 --dtype bfloat16 --device-tag h200
"""

from __future__ import annotations

import argparse
import collections
import datetime
import glob
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
from _common import atomic_write_json, device_name  # noqa: E402
from learner_throughput import device_tag, make_agent, parse_overrides, random_batches  # noqa: E402

from symmgrid_mjx.agents import rlpd, update  # noqa: E402


def summarise_trace(trace_file: str, top: int) -> dict[str, Any]:
    """Group complete ('X') events by name, per process; device processes are those named /device:..."""
    with gzip.open(trace_file, "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    pnames = {e["pid"]: e["args"].get("name", "") for e in events
              if e.get("ph") == "M" and e.get("name") == "process_name"}
    by_proc: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for e in events:
        if e.get("ph") != "X" or "dur" not in e:
            continue
        p = pnames.get(e.get("pid"), str(e.get("pid")))
        by_proc[p][e.get("name", "?")] += float(e["dur"])
        counts[p][e.get("name", "?")] += 1
    out = {}
    for p, c in by_proc.items():
        total = sum(c.values())
        out[p] = {"total_us": total, "num_events": sum(counts[p].values()),
                  "top": [{"name": n[:160], "us": us, "share": us / total if total else 0.0, "count": counts[p][n]}
                          for n, us in c.most_common(top)]}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=128)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--utd", type=int, default=8)
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--top", type=int, default=40)
    p.add_argument("--seeds", type=int, default=1, help="vmap the update over this many agents (as training does)")
    p.add_argument("--agent", default="",
                   help="config overrides, e.g. 'network.conv_trunk=patch4;critic_actor_ratio=4' (NetworkConfig "
                        "fields with or without 'network.'; the default ratio is --utd)")
    p.add_argument("--device-tag", default=None)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    tag = a.device_tag or device_tag()
    try:
        overrides = parse_overrides(a.agent)
    except ValueError as e:
        p.error(str(e))
    agent = make_agent(a.res, a.dtype, a.utd, overrides)
    batches = random_batches(a.utd, a.batch, a.res)
    step = jax.jit(update, donate_argnums=0)
    if a.seeds > 1:  # independent agents and data per seed, one vmapped program (the training loop's layout)
        stack = lambda trees: jax.tree.map(lambda *x: jax.numpy.stack(x), *trees)  # noqa: E731
        agent = stack([agent.replace(rng=jax.random.PRNGKey(i)) for i in range(a.seeds)])
        batches = stack([random_batches(a.utd, a.batch, a.res, seed=i) for i in range(a.seeds)])
        step = jax.jit(jax.vmap(update), donate_argnums=0)
    compiled = step.lower(agent, batches).compile()
    for _ in range(3):
        agent, info = compiled(agent, batches)
    jax.block_until_ready(agent)
    t = time.perf_counter()
    for _ in range(a.calls):
        agent, info = compiled(agent, batches)
    jax.block_until_ready(agent)
    untraced = time.perf_counter() - t
    n_upd = a.calls * a.utd * a.seeds  # critic updates summed over seeds
    logdir = tempfile.mkdtemp(prefix="profile_update_")
    with jax.profiler.trace(logdir, create_perfetto_trace=True):
        for _ in range(a.calls):
            agent, info = compiled(agent, batches)
        jax.block_until_ready(agent)
    files = glob.glob(f"{logdir}/**/*.trace.json.gz", recursive=True)
    summary = summarise_trace(files[0], a.top) if files else {"error": f"no trace.json.gz under {logdir}"}
    for proc in summary.values():
        if isinstance(proc, dict) and "total_us" in proc:
            proc["us_per_critic_update"] = proc["total_us"] / n_upd
    payload = {
        "benchmark": "profile_update", "device": device_name(), "device_tag": tag,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "jax": jax.__version__,
        "command": " ".join(["profile_update.py"] + (argv if argv is not None else sys.argv[1:])),
        "res": a.res, "dtype": a.dtype, "batch": a.batch, "utd": a.utd, "calls": a.calls, "seeds": a.seeds,
        "agent_overrides": a.agent, "agent_config": agent.config.to_dict(),
        "update_loop": "unroll" if rlpd.cpu_unrolls(agent.config) else "scan",
        "untraced_ms_per_critic_update": 1e3 * untraced / n_upd,
        "untraced_critic_updates_per_s": n_upd / untraced,
        "processes": summary,
    }
    out = Path(a.out) if a.out else ROOT / "benchmarks" / "results" / f"profile_update_{tag}_{a.res}_{a.dtype}.json"
    atomic_write_json(out, payload)
    print(f"{a.res}^2 {a.dtype}: {payload['untraced_critic_updates_per_s']:.1f} critic upd/s untraced -> {out}")
    for pname, proc in summary.items():
        if isinstance(proc, dict) and "top" in proc:
            print(f"[{pname}] {proc['us_per_critic_update']:.0f} us/update in {proc['num_events']} events")
            for r in proc["top"][:12]:
                print(f"   {r['share']:6.1%} {r['us'] / n_upd:8.1f} us/upd x{r['count']:<5} {r['name'][:100]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
