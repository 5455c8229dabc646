"""Sampled transitions/s of the on-device symmetric buffer vs a host NumPy + per-image cv2.remap
rendition of the reference approach, at K = 27, W = 0.3, batch 256, two 128x128 cameras (`wrist_1`
egocentric, `front` exocentric and warped). Also reports compile time and bytes per real transition.

Plain jax/numpy/cv2 only (runs on an offline GPU host). Writes
benchmarks/results/buffer_throughput_<device-tag>.json atomically.
  python benchmarks/buffer_throughput.py --iters 20 --capacity 2000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import write_result  # noqa: E402
from baselines.host_buffer import HostSymmetricBuffer  # noqa: E402

from symmgrid_mjx.buffer import ReplaySpec, init, insert_sequence, sample  # noqa: E402
from symmgrid_mjx.symmetry import SymmetryConfig, TransitionLayout, warp_images  # noqa: E402

PAPER_M128 = np.array([[-66.3742, 99.7526, 62.9547], [5.5959, 4.3313, 21.4402], [-1.0581, 0.0157, 1]])
RES = 128
SHAPES = {"wrist_1": (RES, RES, 3), "front": (RES, RES, 3)}
ACTION_DIM = 7


def device_tag() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return "cpu"
    kind = d.device_kind.lower()
    for name in ("h200", "h100", "a100", "l4"):
        if name in kind:
            return name
    return "".join(c if c.isalnum() else "_" for c in kind)


def fake_transitions(key: jax.Array, steps: int, n: int) -> dict:
    """Random transitions (T, N, ...) made on device; resets with random yaw (rz +-pi/6, rx = pi)."""
    ks = jax.random.split(key, 6)
    img = lambda k: jax.random.randint(k, (steps, n, RES, RES, 3), 0, 256, jnp.int32).astype(jnp.uint8)  # noqa: E731
    state = jax.random.normal(ks[0], (steps, n, 19)) * 0.05
    yaw = jax.random.uniform(ks[1], (steps, n), minval=-0.52, maxval=0.52) / 2
    quat = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw), jnp.zeros_like(yaw)], -1)  # rx=pi, rz
    reset = jnp.concatenate([jnp.broadcast_to(jnp.array([0.5, 0.0, 0.2]), (steps, n, 3)), quat], -1)
    obs = {"state": state, "wrist_1": img(ks[2]), "front": img(ks[3])}
    nxt = {"state": state + 0.01, "wrist_1": img(ks[4]), "front": img(ks[5])}
    dones = (jnp.arange(steps) % 50 == 49)[:, None] & jnp.ones((steps, n), bool)
    return {"observations": obs, "next_observations": nxt, "actions": jnp.zeros((steps, n, ACTION_DIM)),
            "rewards": jnp.zeros((steps, n)), "masks": jnp.ones((steps, n)), "dones": dones,
            "reset_pose": reset}


def bench_ours(frame: str, args: argparse.Namespace) -> dict:
    layout = TransitionLayout.create(ego_keys=("wrist_1",), exo={"front": PAPER_M128})
    cfg = SymmetryConfig(K=args.K, width=args.width, frame=frame)
    spec = ReplaySpec.create(layout, cfg, args.num_worlds, args.capacity, SHAPES, ACTION_DIM)
    gen = lambda k: fake_transitions(k, spec.lane_capacity, spec.num_worlds)  # noqa: E731
    fill = jax.jit(lambda s, k: insert_sequence(spec, s, gen(k)), donate_argnums=0)
    st = jax.block_until_ready(fill(jax.jit(lambda: init(spec))(), jax.random.key(0)))
    fn = jax.jit(lambda s, k: sample(spec, s, k, args.batch))
    t0 = time.perf_counter()
    compiled = fn.lower(st, jax.random.key(1)).compile()
    compile_s = time.perf_counter() - t0
    for i in range(3):  # warm-up
        jax.block_until_ready(compiled(st, jax.random.key(100 + i)))
    times = []
    for i in range(args.iters):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(st, jax.random.key(i)))
        times.append(time.perf_counter() - t0)
    per_batch = float(np.median(times))
    k1 = ReplaySpec.create(layout, SymmetryConfig(K=1, width=args.width), args.num_worlds, args.capacity,
                           SHAPES, ACTION_DIM)
    return {"per_s": args.batch / per_batch, "ms_per_batch": 1e3 * per_batch,
            "ms_per_batch_min": 1e3 * min(times), "compile_s": compile_s,
            "bytes_per_transition": spec.bytes_per_transition,
            "bytes_per_transition_K1": k1.bytes_per_transition, "real_capacity": spec.capacity}


def bench_warp(args: argparse.Namespace) -> dict:
    """Raw batched warp throughput (2 x batch 128^2 images, per-sample homographies)."""
    rng = np.random.default_rng(0)
    imgs = jnp.asarray(rng.integers(0, 256, (2 * args.batch, RES, RES, 3), dtype=np.uint8))
    hs = jnp.asarray(np.eye(3) + rng.normal(0, 1e-3, (2 * args.batch, 3, 3)), jnp.float32)
    fn = jax.jit(warp_images)
    jax.block_until_ready(fn(imgs, hs))
    t0 = time.perf_counter()
    for _ in range(args.iters):
        jax.block_until_ready(fn(imgs, hs))
    dt = (time.perf_counter() - t0) / args.iters
    # parity with cv2 on one image (documented tolerance: <= 2 grey levels)
    h = np.asarray(hs[0], np.float64)
    ref = cv2.warpPerspective(np.asarray(imgs[0]), h, (RES, RES),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    diff = int(np.abs(np.asarray(fn(imgs[:1], hs[:1]))[0].astype(int) - ref).max())
    return {"images_per_s": 2 * args.batch / dt, "max_abs_diff_vs_cv2": diff}


def bench_baseline(args: argparse.Namespace) -> dict:
    buf = HostSymmetricBuffer(args.capacity, 19, ACTION_DIM, SHAPES, {"front": PAPER_M128}, args.K,
                              args.width)
    rng = np.random.default_rng(0)
    n = 100
    for _ in range(0, args.capacity, n):
        img = lambda: rng.integers(0, 256, (n, RES, RES, 3), dtype=np.uint8)  # noqa: E731
        buf.insert({"observations": {"state": rng.normal(size=(n, 19)).astype(np.float32), "wrist_1": img(),
                                     "front": img()},
                    "next_observations": {"state": rng.normal(size=(n, 19)).astype(np.float32),
                                          "wrist_1": img(), "front": img()},
                    "actions": np.zeros((n, ACTION_DIM), np.float32), "rewards": np.zeros(n, np.float32),
                    "masks": np.ones(n, np.float32)})
    buf.sample(args.batch, rng)  # warm-up
    times = []
    for _ in range(args.baseline_iters or args.iters):
        t0 = time.perf_counter()
        buf.sample(args.batch, rng)
        times.append(time.perf_counter() - t0)
    per_batch = float(np.median(times))
    # share of the time in cv2.remap (the reference spent 85-95% there)
    mp = buf.maps["front"]
    o = buf.obs["front"][: args.batch]
    t0 = time.perf_counter()
    for i in range(args.batch):
        for _ in range(2):
            cv2.remap(o[i], mp[i, 0], mp[i, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    remap_s = time.perf_counter() - t0
    return {"per_s": args.batch / per_batch, "ms_per_batch": 1e3 * per_batch,
            "remap_share": remap_s / per_batch,
            "bytes_per_transition": buf.nbytes / args.capacity, "cv2_threads": cv2.getNumThreads()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device-tag", default=None, help="suffix of the JSON file (default: from jax)")
    p.add_argument("--iters", type=int, default=20, help="timed batches for ours")
    p.add_argument("--baseline-iters", type=int, default=None, help="timed batches for the baseline")
    p.add_argument("--capacity", type=int, default=2000, help="real transitions in each buffer")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--K", type=int, default=27)
    p.add_argument("--width", type=float, default=0.30)
    p.add_argument("--num-worlds", type=int, default=16)
    p.add_argument("--out-dir", default=str(Path(__file__).resolve().parent / "results"))
    args = p.parse_args()
    tag = args.device_tag or device_tag()
    ours = bench_ours("relative", args)
    ours_base = bench_ours("base", args)
    warp = bench_warp(args)
    base = bench_baseline(args)
    result = {
        "K": args.K, "width": args.width, "batch": args.batch,
        "ours_per_s": ours["per_s"], "baseline_per_s": base["per_s"], "ratio": ours["per_s"] / base["per_s"],
        "extras": {
            "ours_frame": "relative (per-sample H from each transition's reset rotation)",
            "ours_relative": ours, "ours_base_frame_precomputed_H": ours_base,
            "ratio_base_frame": ours_base["per_s"] / base["per_s"],
            "warp_only": warp, "baseline": base,
            "cameras": {"wrist_1": "egocentric (pointer only)", "front": "exocentric (warped)"},
            "resolution": RES, "capacity_real": args.capacity, "num_worlds": args.num_worlds,
            "iters": args.iters, "jax": jax.__version__, "cv2": cv2.__version__,
            "host_cpus": os.cpu_count(), "timing": "median over iters, block_until_ready per batch",
        },
    }
    out = Path(args.out_dir) / f"buffer_throughput_{tag}.json"
    result = write_result(out, "buffer_throughput", result)
    keys = ("device", "K", "batch", "ours_per_s", "baseline_per_s", "ratio")
    print(json.dumps({k: result[k] for k in keys}))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
