"""Env-steps/s of the batched sims (peg insertion; `--tasks` adds others): physics only, and + 2 cameras.

One env-step = one 10 Hz policy step with all its physics substeps (20 x 5 ms), the impedance
controller on every substep, the SERL observation, and (with cameras) wrist_1 + wrist_2 rendered by
`mjx.render`. Actions are random in [-1, 1] so the arm moves. Compile time is reported apart.

Each camera row also times the render alone (`render_ms`) and records how many geoms hidden-geom
culling drops and on which share of the steps the guard let it. `--impls warp,c` times each
physics-only row and each camera row once per `EnvConfig.impl` (speed-ups against the first; "c":
MuJoCo C physics through one host callback per substep, for CPU hosts).
The timed loop steps the donated state forward, as
training does: `--repeats` blocks of `--steps` steps, the median block reported (every block kept);
`--loops python,scan` times each default camera row both with one jitted call per step and with each
block as one jitted `lax.scan` (how `training.loop.train_call` steps).
Baseline in the same run: the same scene stepped with plain CPU MuJoCo
(`mujoco.mj_step`), one world in a Python loop, with a NumPy joint-space PD + bias controller (cheaper
than ours, so it flatters the baseline), without and with `mujoco.Renderer` for the two cameras.

    python benchmarks/env_throughput.py --worlds 16,64 --res 64,128 --device-tag cpu
Writes benchmarks/results/env_throughput_<device-tag>.json (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import atomic_write_json, header, warp_captures

RESULTS = Path(__file__).resolve().parent / "results"



def bench_mjx(nworld: int, cameras: tuple[str, ...], res: int, steps: int, physics: tuple[float, int] = (0.005, 20),
              repeats: int = 1, loop: str = "python", impl: str = "warp", task: str = "peg_insert") -> dict:
    from symmgrid_mjx.envs import BatchedEnv, EnvConfig, make_env

    t0 = time.perf_counter()
    cfg = EnvConfig(task=task, image_size=res or 128, cameras=cameras, physics_dt=physics[0],
                    substeps=physics[1], impl=impl)
    env = make_env(cfg, num_worlds=nworld)
    be = BatchedEnv(env)
    key = jax.random.PRNGKey(0)
    s = be.reset(key)
    acts = jax.random.uniform(key, (8, nworld, env.action_size), minval=-1.0, maxval=1.0)
    s = be.step(s, acts[0], key)
    jax.block_until_ready(s.obs["state"])
    compile_s = time.perf_counter() - t0
    def culled_of(st):
        return st.metrics["render_culled"][0]

    if loop == "scan":  # one jitted call per block: `steps` steps under lax.scan, as training's train_call
        def block(st, k):
            def body(carry, i):
                st, n = carry
                st = be.step_worlds(st, acts[i % 8], jax.random.split(jax.random.fold_in(k, i), nworld))
                return (st, n + culled_of(st)), None
            return jax.lax.scan(body, (st, jnp.zeros((), jnp.float32)), jnp.arange(steps))[0]

        block = jax.jit(block, donate_argnums=(0,))
        t0 = time.perf_counter()
        s, _ = block(s, key)  # compile + warm-up
        jax.block_until_ready(s.obs["state"])
        compile_s += time.perf_counter() - t0
    else:
        for i in range(3):  # warm-up
            s = be.step(s, acts[i % 8], key)
        jax.block_until_ready(s.obs["state"])
    blocks = []  # seconds per block of `steps` steps; the row reports the median block
    culled = []  # per block: steps whose render ran with the culled BVH (device scalars, read after timing)
    captures0 = warp_captures()
    for r in range(repeats):
        t0 = time.perf_counter()
        if loop == "scan":
            s, n = block(s, jax.random.fold_in(key, r))
        else:
            n = []
            for i in range(steps):
                s = be.step(s, acts[i % 8], jax.random.fold_in(key, r * steps + i))
                n.append(culled_of(s))
        jax.block_until_ready((s.obs, s.reward))
        blocks.append(time.perf_counter() - t0)
        culled.append(n)
    dt = float(np.median(blocks))
    captures = warp_captures()
    nacon = getattr(s.pipeline_state._impl, "nacon", None)  # MJX-Warp: active contacts over all worlds, now
    row = {
        "task": task,
        "impl": env.backend,  # mjx-warp, or mujoco-c (EnvConfig.impl="c": MuJoCo C through a host callback)
        "nworld": nworld,
        "cameras": len(cameras),
        "resolution": res if cameras else 0,
        "env_steps_per_s": nworld * steps / dt,
        "physics_dt": physics[0],
        "substeps": physics[1],
        "compile_s": compile_s,
        "steps_timed": steps * repeats,
        "repeats": repeats,
        "loop": loop,
        # CUDA graphs Warp captured per timed step (0 when every call replays; always 0 on CPU)
        "warp_captures_per_step": None if captures is None else (captures - captures0) / (steps * repeats),
        "block_env_steps_per_s": [nworld * steps / b for b in blocks],
        "contacts_per_world": None if nacon is None else float(np.asarray(nacon).sum()) / nworld,
    }
    if cameras:
        row["culled_geoms"] = int(env.culled_geoms.size)
        # share of the timed steps rendered with the culled BVH (the rest fell back to every geom)
        row["culled_render_fraction"] = float(sum(float(jnp.sum(jnp.asarray(n))) for n in culled)) / (steps * repeats)
        # the render alone (refit BVH + render + unpack), same worlds, same state
        render = jax.jit(env.render_batch)
        jax.block_until_ready(render(s.pipeline_state))
        t0 = time.perf_counter()
        for _ in range(steps):
            out = render(s.pipeline_state)
        jax.block_until_ready(out)
        row["render_ms"] = 1e3 * (time.perf_counter() - t0) / steps
        row["step_ms"] = 1e3 * dt / steps
        row["render_features"] = env.render_features
    return row


def bench_cpu_mujoco(render: bool, res: int, steps: int) -> dict:
    import mujoco

    from symmgrid_mjx.envs import assets
    from symmgrid_mjx.robot import fr3

    m = assets.compile_scene("peg_insert", "peg_insert_tool")
    d = mujoco.MjData(m)
    env_q = None
    try:
        from symmgrid_mjx.envs import EnvConfig, make_env

        env_q = make_env(EnvConfig(cameras=()), num_worlds=1).q_reset
    except Exception:  # noqa: BLE001 - the baseline still runs from home
        env_q = np.array(fr3.Q_HOME)
    d.qpos[:7] = env_q
    d.qpos[7:9] = 0.01
    mujoco.mj_forward(m, d)
    renderer = mujoco.Renderer(m, res, res) if render else None
    rng = np.random.default_rng(0)
    kp, kd = 200.0, 20.0
    t0 = time.perf_counter()
    for _ in range(steps):
        q_target = env_q + rng.uniform(-0.02, 0.02, 7)
        for _ in range(20):
            d.ctrl[:7] = kp * (q_target - d.qpos[:7]) - kd * d.qvel[:7] + d.qfrc_bias[:7]
            mujoco.mj_step(m, d)
        if renderer is not None:
            for cam in ("wrist_1", "wrist_2"):
                renderer.update_scene(d, camera=cam)
                renderer.render()
    dt = time.perf_counter() - t0
    return {
        "impl": "mujoco-cpu-1world",
        "nworld": 1,
        "cameras": 2 if render else 0,
        "resolution": res if render else 0,
        "env_steps_per_s": steps / dt,
        "compile_s": 0.0,
        "steps_timed": steps,
    }


def _physics_setting(text: str) -> tuple[float, int]:
    """'0.01x10' -> (0.01, 10), checked by EnvConfig before anything runs."""
    from symmgrid_mjx.envs import EnvConfig

    dt_s, _, n_s = text.partition("x")
    try:
        dt, n = float(dt_s), int(n_s)
        EnvConfig(physics_dt=dt, substeps=n, cameras=())
    except ValueError as e:
        allowed = "DTxN with DT*N = 0.1 s, e.g. 0.01x10"
        raise argparse.ArgumentTypeError(f"{text!r} is invalid ({e}); allowed: {allowed}") from None
    return dt, n


def _choose_gl() -> None:
    """mujoco reads MUJOCO_GL once, when it is first imported, so set it (--gl; else osmesa on a CPU host)
    before anything imports symmgrid_mjx or mujoco (argument parsing does, for --alt-physics)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--gl", default=None)
    gl = pre.parse_known_args()[0].gl
    if gl:
        os.environ["MUJOCO_GL"] = gl
    if jax.devices()[0].platform == "cpu":  # GPU hosts: pass --gl egl where EGL libraries exist
        os.environ.setdefault("MUJOCO_GL", "osmesa")


def main() -> None:
    _choose_gl()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default="16,64", help="comma-separated world counts")
    ap.add_argument("--res", default="64,128", help="comma-separated camera resolutions")
    ap.add_argument("--steps", type=int, default=10, help="timed env steps per block")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed blocks per row; a row reports the median block (all blocks are kept)")
    ap.add_argument("--baseline-steps", type=int, default=50)
    ap.add_argument("--skip-physics-only", action="store_true")
    ap.add_argument("--alt-physics", default=None, metavar="DTxN", type=_physics_setting,
                    help="also time the largest world count at this physics setting, e.g. 0.01x10 "
                         "(benchmarks/physics_stability.py checks its accuracy); the default is 0.005x20")
    ap.add_argument("--impls", default="warp",
                    help="EnvConfig.impl values, each timed for the physics-only and default camera rows; the "
                         "first is the baseline (e.g. warp,c)")
    ap.add_argument("--loops", default="python",
                    help="how the timed steps are called, each timed for the default camera rows: python (one "
                         "jitted step per call) and/or scan (a block of --steps steps in one jitted lax.scan, "
                         "as training calls it); the first is the baseline")
    ap.add_argument("--tasks", default="peg_insert", help="comma-separated tasks, each timed with every setting")
    ap.add_argument("--append", action="store_true", help="add rows to an existing JSON of the same tag")
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    ap.add_argument("--out", default=None, help="JSON path (default results/env_throughput_<tag>.json)")
    ap.add_argument("--gl", default=None, help="MUJOCO_GL for the baseline renderer (osmesa/egl)")
    args = ap.parse_args()
    impls = [x for x in args.impls.split(",") if x]
    if not impls or any(x not in ("warp", "c") for x in impls):
        ap.error(f"--impls={args.impls!r} is invalid; allowed: a comma-separated subset of warp,c")
    loops = [x for x in args.loops.split(",") if x]
    if not loops or any(x not in ("python", "scan") for x in loops):
        ap.error(f"--loops={args.loops!r} is invalid; allowed: a comma-separated subset of python,scan")
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}={getattr(args, name)} is invalid; allowed: an integer >= 1")
    try:
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass
    from symmgrid_mjx.envs.registry import available_tasks

    tasks = [x for x in args.tasks.split(",") if x]
    if not tasks or any(x not in available_tasks() for x in tasks):
        ap.error(f"--tasks={args.tasks!r} is invalid; allowed: a comma-separated subset of "
                 f"{','.join(available_tasks())}")
    worlds = [int(w) for w in args.worlds.split(",")]
    resolutions = [int(r) for r in args.res.split(",")]
    tag = args.device_tag or jax.devices()[0].platform
    out = Path(args.out) if args.out else RESULTS / f"env_throughput_{tag}.json"
    rows = json.loads(out.read_text())["rows"] if args.append and out.exists() else []
    RESULTS.mkdir(parents=True, exist_ok=True)

    def flush() -> None:
        doc = {
            **header("env_throughput"),
            "tasks": tasks,
            "substeps": 20,
            "physics_dt": 0.005,
            "rows": rows,
        }
        base = [r for r in rows if r["impl"] == "mujoco-cpu-1world"]
        for r in rows:
            ref = [b for b in base if "env_steps_per_s" in b and b["cameras"] == r["cameras"]
                   and b["resolution"] == r["resolution"]]
            if ref and r["impl"] != "mujoco-cpu-1world":
                r["ratio_vs_cpu_mujoco"] = r["env_steps_per_s"] / ref[0]["env_steps_per_s"]
        atomic_write_json(out, doc)

    if args.baseline_steps > 0:
        rows.append(bench_cpu_mujoco(False, 0, args.baseline_steps))
        flush()
    for task, n in ((t, n) for t in tasks for n in worlds):
        for res in ([] if args.skip_physics_only else [0]) + resolutions:
            cams = ("wrist_1", "wrist_2") if res else ()
            base = None
            # the baseline impl first; camera rows also under each further loop, all against the first row
            variants = [(impls[0], lp) for lp in (loops if res else loops[:1])] + [(im, loops[0]) for im in impls[1:]]
            for im, lp in variants:
                rows.append(bench_mjx(n, cams, res, args.steps, repeats=args.repeats, loop=lp, impl=im, task=task))
                if base is None:
                    base = rows[-1]
                else:
                    rows[-1][f"speedup_vs_{impls[0]}_{loops[0]}"] = (
                        rows[-1]["env_steps_per_s"] / base["env_steps_per_s"])
                print(rows[-1], flush=True)
                flush()
    if args.alt_physics:
        for res in ([0] if not args.skip_physics_only else []) + resolutions:
            cams = ("wrist_1", "wrist_2") if res else ()
            rows.append(bench_mjx(max(worlds), cams, res, args.steps, physics=args.alt_physics,
                                  repeats=args.repeats))
            print(rows[-1], flush=True)
            flush()
    # Renderer baseline last: without a GL backend, mujoco.Renderer can abort the process (GLFW, no DISPLAY).
    if args.baseline_steps > 0:
        for res in resolutions:
            if not os.environ.get("MUJOCO_GL"):
                rows.append({"impl": "mujoco-cpu-1world", "cameras": 2, "resolution": res,
                             "error": "not run: no MUJOCO_GL backend on this host (pass --gl osmesa|egl)"})
                continue
            try:
                rows.append(bench_cpu_mujoco(True, res, max(5, args.baseline_steps // 5)))
            except Exception as e:  # noqa: BLE001 - no GL on this host: say so in the JSON
                rows.append({"impl": "mujoco-cpu-1world", "cameras": 2, "resolution": res, "error": str(e)[:200]})
            flush()
    flush()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
