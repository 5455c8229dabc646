"""Controller rate: SERL's impedance law at our 5 ms substep (x20) against SERL's own 1 kHz (1 ms x100).

The same peg-insertion resets (seeded, state only, `cameras=()`) run under both settings with
`vmap(Env.step)` (no auto-reset) and three scripts:
- "hold": zero actions (SERL: hold the current pose) from the reset: the TCP drift;
- "expert": `peg_insert_expert` (noise 0), closed loop, for the episode's 100 steps: success rate and
  steps to success, and the path and wrench differences along the way;
- "press_slide": 3 cm beside the hole, descend onto the board's top and press (the 1 cm z clip of
  COMPLIANCE: ~20 N), then slide 3 cm along y while pressing (the 3 mm xy clip: <= 6 N of push against
  friction); orientation held at the target's. Actions are computed from the state, as the expert's.
Per script: the TCP path difference between the settings (3-D distance per step and world: RMS and max,
mm), the difference of the obs `state`'s tcp_force (SERL's K_F_ext_hat_K; vector difference: RMS and
max, N; for press_slide also without the touchdown steps, whose impact transient the obs samples only
at a step's last substep) and tcp_torque (Nm), and each setting's |force| mean and max and speed (policy
steps/s of the batch, compile excluded). Also the controller's own cost: one jitted, vmapped `control`
cycle over 4096 states on this device.

    timeout 600 python benchmarks/controller_rate.py --device-tag cpu
Writes benchmarks/results/controller_rate_<device-tag>.json (atomically, `_common.write_result`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from _common import write_result

RESULTS = Path(__file__).resolve().parent / "results"
SETTINGS = ((0.005, 20), (0.001, 100))  # ours (the EnvConfig default), SERL's 1 kHz
SCRIPTS = {"hold": 10, "expert": 100, "press_slide": 80}  # policy steps each
FORCE, TORQUE = slice(1, 4), slice(10, 13)  # in obs["state"] (serl.STATE_FIELDS, sorted keys)


def press_slide(info: dict[str, Any], t: jnp.ndarray) -> jnp.ndarray:
    """Steps 0-19: to 3 cm beside the hole, 1 cm above the board; 20-39: press down; 40-79: slide +y 3 cm
    (1 cm/s) while pressing. Base-frame P control of the peg tip, mapped to a policy action."""
    from symmgrid_mjx.envs.tasks.peg_insert import HOLE_DEPTH
    from symmgrid_mjx.robot import fr3, serl

    task = serl.PEG_INSERT
    tcp, tip, hole = info["tcp_pose"], info["peg_tip"], info["hole_bottom"]
    top = hole[2] + HOLE_DEPTH
    slide = jnp.clip((t - 40) * 0.001, 0.0, 0.03)
    goal = jnp.stack([hole[0] + 0.03, hole[1] + slide, jnp.where(t < 20, top + 0.01, top - 0.02)])
    rot_err = fr3.rot_error(serl.quat_xyzw_to_mat(tcp[3:]), serl.quat_xyzw_to_mat(info["target_pose"][3:]))
    a_base = jnp.clip(jnp.concatenate([(goal - tip) / task.action_scale[0], rot_err / task.action_scale[1]]), -1, 1)
    a = serl.serl_adjoint_inv(tcp) @ a_base
    return (a / jnp.maximum(1.0, jnp.max(jnp.abs(a))))[: task.action_dim]


def rollout(dt: float, substeps: int, impl: str, worlds: int, seed: int) -> dict[str, Any]:
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.experts import peg_insert_expert

    env = make_env(EnvConfig(task="peg_insert", cameras=(), impl=impl, physics_dt=dt, substeps=substeps),
                   num_worlds=worlds)
    reset = jax.jit(jax.vmap(env.reset))
    policies = {
        "hold": lambda info, t: jnp.zeros(env.action_size),
        "expert": lambda info, t: peg_insert_expert(info, jax.random.PRNGKey(0)),
        "press_slide": press_slide,
    }
    out: dict[str, Any] = {}
    t_all = time.perf_counter()
    for name, steps in SCRIPTS.items():
        pol = policies[name]
        step = jax.jit(lambda s, t, pol=pol: jax.vmap(env.step)(s, jax.vmap(pol, in_axes=(0, None))(s.info, t)))
        s = reset(jax.random.split(jax.random.PRNGKey(seed), worlds))
        tcp0 = np.asarray(s.info["tcp_pose"])[:, :3]
        rec: dict[str, list[np.ndarray]] = {"tcp": [], "force": [], "torque": [], "success": []}
        t0 = time.perf_counter()
        for t in range(steps):
            if t == 1:  # step 0 compiled: time the rest
                compile_s, t0 = time.perf_counter() - t0, time.perf_counter()
            s = step(s, jnp.asarray(t, jnp.float32))
            st = np.asarray(s.obs["state"])
            rec["tcp"].append(np.asarray(s.info["tcp_pose"])[:, :3])
            rec["force"].append(st[:, FORCE])
            rec["torque"].append(st[:, TORQUE])
            rec["success"].append(np.asarray(s.metrics["success"]) > 0)
        arr = {k: np.stack(v) for k, v in rec.items()}  # (steps, worlds, ...)
        arr["tcp0"] = tcp0
        arr["steps_per_s"] = (steps - 1) / (time.perf_counter() - t0)  # policy steps of all worlds, compile excluded
        arr["compile_s"] = compile_s
        out[name] = arr
    out["total_wall_s"] = time.perf_counter() - t_all
    return out


def compare(name: str, a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """`a`: 5 ms, `b`: 1 ms (reference)."""
    dist = np.linalg.norm(a["tcp"] - b["tcp"], axis=-1) * 1e3
    df = np.linalg.norm(a["force"] - b["force"], axis=-1)
    dtq = np.linalg.norm(a["torque"] - b["torque"], axis=-1)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    row: dict[str, Any] = {
        "tcp_diff_rms_mm": rms(dist), "tcp_diff_max_mm": float(dist.max()),
        "force_diff_rms_N": rms(df), "force_diff_max_N": float(df.max()),
        "torque_diff_rms_Nm": rms(dtq), "torque_diff_max_Nm": float(dtq.max()),
    }
    for tag, r in (("5ms", a), ("1ms", b)):
        f = np.linalg.norm(r["force"], axis=-1)
        row[f"force_mean_N_{tag}"] = float(f.mean())
        row[f"force_max_N_{tag}"] = float(f.max())
        row[f"policy_steps_per_s_{tag}"] = float(r["steps_per_s"])
        row[f"first_step_s_{tag}"] = float(r["compile_s"])
        if name == "hold":
            row[f"drift_max_mm_{tag}"] = float(np.linalg.norm(r["tcp"] - r["tcp0"][None], axis=-1).max() * 1e3)
        if name == "expert":
            succ = r["success"]
            first = np.where(succ.any(0), succ.argmax(0) + 1, -1)
            row[f"success_rate_{tag}"] = float((first > 0).mean())
            row[f"steps_to_success_{tag}"] = [int(x) for x in first]
            row[f"mean_steps_to_success_{tag}"] = float(first[first > 0].mean()) if (first > 0).any() else None
        if name == "press_slide":
            press = np.linalg.norm(r["force"][20:], axis=-1)
            row[f"force_press_slide_mean_N_{tag}"] = float(press.mean())
    if name == "press_slide":
        # Without the touchdown (steps 20-24): the obs samples the F/T sensor at a step's last substep only,
        # so an impact transient shows up in whichever run happens to sample it.
        df_steady = np.linalg.norm(a["force"][25:] - b["force"][25:], axis=-1)
        row["force_diff_rms_N_after_touchdown"] = rms(df_steady)
        row["force_diff_max_N_after_touchdown"] = float(df_steady.max())
        touch = np.linalg.norm(np.stack([a["force"][20:25], b["force"][20:25]]), axis=-1).max(1)  # (2, worlds)
        row["touchdown_force_max_N_5ms"], row["touchdown_force_max_N_1ms"] = (v.round(1).tolist() for v in touch)
        y = (a["tcp"][-1, :, 1] - a["tcp"][39, :, 1], b["tcp"][-1, :, 1] - b["tcp"][39, :, 1])
        row["slide_y_mm_5ms"], row["slide_y_mm_1ms"] = (float(v.mean() * 1e3) for v in y)
    return row


def controller_cycle_us(n: int = 4096, reps: int = 50) -> dict[str, float]:
    """One jitted vmapped `control` cycle over `n` random states (min and median of `reps`, us)."""
    from symmgrid_mjx.robot import controller as ctl
    from symmgrid_mjx.robot import fr3, serl

    rng = np.random.default_rng(0)
    q = jnp.asarray(np.asarray(fr3.Q_HOME) + 0.2 * rng.normal(size=(n, 7)), jnp.float32)
    dq = jnp.asarray(0.3 * rng.normal(size=(n, 7)), jnp.float32)
    bias = jnp.asarray(rng.normal(size=(n, 7)), jnp.float32)
    pos, rot = jax.vmap(fr3.tcp_fk)(q)
    quat = jax.vmap(serl.mat_to_quat_xyzw)(rot)
    p = ctl.PRECISION
    cs = jax.vmap(lambda a, b, c: ctl.init_state(a, b, c, p))(pos, quat, q)
    f = jax.jit(jax.vmap(lambda cs, tp, tq, q, dq, b: ctl.control(p, cs, tp, tq, q, dq, b, 0.001, 0.5 * b)))
    args = (cs, pos + 0.01, quat, q, dq, bias)
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return {"worlds": n, "min_us": float(np.min(ts) * 1e6), "median_us": float(np.median(ts) * 1e6)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--impl", default="c", help="EnvConfig.impl (c: MuJoCo C, the fast one on a CPU)")
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    args = ap.parse_args()
    try:
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass
    tag = args.device_tag or jax.devices()[0].platform
    runs = [rollout(dt, n, args.impl, args.worlds, args.seed) for dt, n in SETTINGS]
    rows = {name: compare(name, runs[0][name], runs[1][name]) for name in SCRIPTS}
    for name, row in rows.items():
        print(name, row, flush=True)
    cyc = controller_cycle_us()
    print("controller cycle", cyc, flush=True)
    out = RESULTS / f"controller_rate_{tag}.json"
    write_result(out, "controller_rate", {
        "task": "peg_insert", "impl": args.impl, "worlds": args.worlds, "seed": args.seed,
        "controller": "compliance",
        "settings": [{"physics_dt": dt, "substeps": n, "wall_s": runs[i]["total_wall_s"]}
                     for i, (dt, n) in enumerate(SETTINGS)],
        "reference": "0.001x100 (SERL's 1 kHz)",
        "steps": SCRIPTS,
        "protocol": ("same seeded resets, vmap(Env.step), no auto-reset; per script the 5 ms run against the 1 ms "
                     "one at each policy step: TCP 3-D distance (RMS, max over steps and worlds), obs state "
                     "tcp_force / tcp_torque vector difference (RMS, max); press_slide: descend beside the hole, "
                     "press (steps 20-39), slide +y 3 cm (40-79)"),
        "scripts": rows,
        "controller_cycle": cyc,
    })
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, RuntimeError) as e:
        print(f"controller_rate: {e}", file=sys.stderr)
        sys.exit(2)
