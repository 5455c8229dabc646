"""Loopback round trip of the robot adapter: `/getstate` + `/pose` + one 128x128 `/getimage` (PNG)
through `FrankaClient` against a fake-robot server process, vs the 100 ms control period.

Starts `python -m symmgrid_mjx.fake_robot --port 0` itself (stopped at the end), sends the
measured pose back as the command (the arm holds), and reports p50/p95/p99/max per route and for the
sum. Writes benchmarks/results/robot_latency_<device>.json atomically.
  python benchmarks/robot_latency.py --iters 300 [--device cpu]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    from symmgrid_mjx.fake_robot import FakeRobotProcess
except ModuleNotFoundError:  # run from a checkout without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from symmgrid_mjx.fake_robot import FakeRobotProcess
from symmgrid_mjx.hardware.client import FrankaClient

PERIOD_MS = 100.0


def stats(ms: np.ndarray) -> dict[str, float]:
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99), "max_ms": float(ms.max()),
            "mean_ms": float(ms.mean()), "p99_fraction_of_period": float(p99 / PERIOD_MS)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--device", default="cpu", help="tag of the result file (robot_latency_<device>.json)")
    ap.add_argument("--out-dir", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    server = FakeRobotProcess(env={"SYMMGRID_ROBOT_TOKEN": ""})  # no token; JAX on the CPU; stderr dropped at the end
    try:
        client = FrankaClient(server.url, timeout=2.0)
        times: dict[str, list[float]] = {"getstate": [], "pose": [], "getimage": [], "total": []}
        for i in range(args.warmup + args.iters):
            t0 = time.perf_counter()
            s = client.get_state()
            t1 = time.perf_counter()
            client.send_pose(s.pose)
            t2 = time.perf_counter()
            img = client.get_image("wrist_1")
            t3 = time.perf_counter()
            assert img.shape == (128, 128, 3)
            if i >= args.warmup:
                laps = {"getstate": t1 - t0, "pose": t2 - t1, "getimage": t3 - t2, "total": t3 - t0}
                for k, dt in laps.items():
                    times[k].append(dt * 1e3)
            time.sleep(max(0.0, 0.02 - (time.perf_counter() - t0)))  # ~50 Hz: leave the sim its CPU
        status = client.status()
    finally:
        server.stop()
    rows = [{"op": k, "n": len(v), **stats(np.asarray(v))} for k, v in times.items()]
    result = {
        "device": args.device,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "period_ms": PERIOD_MS,
        "rows": rows,
        "extras": {
            "route_set": "getstate + pose (hold at measured pose) + getimage wrist_1 128x128 PNG",
            "transport": "HTTP/1.0 over loopback, one TCP connection per request (stdlib http.client)",
            "server": "fake_robot: CPU MuJoCo 5 ms real time + jitted JAX impedance controller; "
                      "mujoco.Renderer (MUJOCO_GL=" + os.environ.get("MUJOCO_GL", "osmesa (default)") + ")",
            "server_lag_resets": status.get("lag_resets"),
            "host_cpus": os.cpu_count(), "host_load_avg_1m": os.getloadavg()[0],
            "python": platform.python_version(), "iters": args.iters,
        },
    }
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"robot_latency_{args.device}.json"
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=".robot_latency_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(result, f, indent=2)
    os.replace(tmp, out)
    for r in rows:
        print(f"{r['op']:>9}: p50 {r['p50_ms']:.2f} ms  p95 {r['p95_ms']:.2f}  p99 {r['p99_ms']:.2f}  "
              f"max {r['max_ms']:.2f}  ({100 * r['p99_fraction_of_period']:.1f}% of the period at p99)")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
