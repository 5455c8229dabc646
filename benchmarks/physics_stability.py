"""Physics stability of the peg-insertion sim at the 10 Hz policy rate for several (physics_dt, substeps).

Documents the choice of 5 ms x 20 substeps. For each setting, the same reset seeds, the scripted
expert (`peg_insert_expert`, vmapped over worlds, noise 0) drives a small batch of state-only worlds
for --steps policy steps. The loop is our own: `jax.vmap(Env.step)` (pure single-world step, no
auto-reset), so success does not end the episode. Per world: expert until success ("insert"), then
--press-steps more expert steps ("press": the expert asks for 4 mm below the hole bottom, but SERL's
safety box floor, box_low z = target z, clips the commanded pose to the seated pose, so this is a
seated hold at the box floor with ~0 N, not a push; the contact-rich phase is the insertion), then
zero actions (SERL's zero action = hold the
current pose; "hold") to the end. Reported per setting: success rate and steps to success; |tcp_force|
(state[1:4]) max/mean per phase; jitter = norm of the per-axis std of the TCP position over the last
--jitter-window steps of the press and of the hold (worlds that reached them); NaNs; the RMS difference
of the TCP trajectory against the first (finest) setting; env-steps/s on this device (4 worlds, the
jitted step loop, compile excluded). 0.02 x 5 is an extra stress setting beyond the 10 ms one.

    timeout 360 python benchmarks/physics_stability.py --device-tag cpu
Writes benchmarks/results/physics_stability_<device-tag>.json (atomically) and physics_stability.png.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from _common import atomic_write_bytes, header

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_SETTINGS = "0.002x50,0.005x20,0.01x10,0.02x5"




def _parse_settings(text: str) -> list[tuple[float, int]]:
    out = []
    for item in text.split(","):
        try:
            dt, n = item.split("x")
            out.append((float(dt), int(n)))
        except ValueError:
            raise ValueError(f"setting {item!r} is invalid; allowed: DTxSUBSTEPS, e.g. 0.005x20") from None
    return out


def run_setting(dt: float, substeps: int, worlds: int, steps: int, seed: int, press: int) -> dict[str, Any]:
    """Roll out expert-then-hold for one setting; per-step host arrays plus timing."""
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.experts import peg_insert_expert
    from symmgrid_mjx.envs.tasks.peg_insert import HOLE_DEPTH

    t0 = time.perf_counter()
    env = make_env(EnvConfig(task="peg_insert", cameras=(), physics_dt=dt, substeps=substeps), num_worlds=worlds)
    reset = jax.jit(jax.vmap(env.reset))
    expert = jax.vmap(lambda info, k: peg_insert_expert(info, k))

    @jax.jit
    def step(state: Any, held: jnp.ndarray, key: jax.Array) -> tuple[Any, jnp.ndarray]:
        a = expert(state.info, jax.random.split(key, worlds))
        a = jnp.where(held[:, None], 0.0, a)
        return jax.vmap(env.step)(state, a), a

    s = reset(jax.random.split(jax.random.PRNGKey(seed), worlds))
    held = np.zeros(worlds, bool)
    first = np.full(worlds, -1)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("tcp", "force", "inside", "success", "held", "pressing", "nan")}
    key = jax.random.PRNGKey(seed + 1)
    compile_s, t_loop = 0.0, 0.0
    for t in range(steps):
        key, k = jax.random.split(key)
        ts = time.perf_counter()
        s, _ = step(s, jnp.asarray(held), k)
        st = np.asarray(s.obs["state"])
        if t == 0:
            compile_s = time.perf_counter() - t0
        else:
            t_loop += time.perf_counter() - ts
        succ = np.asarray(s.metrics["success"]) > 0
        tip, hole = np.asarray(s.info["peg_tip"]), np.asarray(s.info["hole_bottom"])
        qpos = np.asarray(s.pipeline_state.qpos)
        rec["tcp"].append(np.asarray(s.info["tcp_pose"])[:, :3])
        rec["force"].append(np.linalg.norm(st[:, 1:4], axis=1))
        rec["inside"].append(tip[:, 2] < hole[:, 2] + HOLE_DEPTH)
        rec["success"].append(succ)
        rec["held"].append(held.copy())  # zero action was commanded on this step
        rec["pressing"].append((first > 0) & ~held)  # expert step after success: seated and pushed
        rec["nan"].append(~np.isfinite(st).all(1) | ~np.isfinite(qpos).all(1))
        first[(first < 0) & succ] = t + 1
        held = held | ((first > 0) & (t + 1 - first >= press))
    arr = {k: np.stack(v) for k, v in rec.items()}  # (steps, worlds, ...)
    arr["first"] = first
    arr["compile_s"] = compile_s
    arr["env_steps_per_s"] = worlds * (steps - 1) / t_loop
    return arr


def summarize(dt: float, n: int, a: dict[str, Any], ref: dict[str, Any] | None, window: int) -> dict[str, Any]:
    first = a["first"]
    ok = first > 0
    inserting = a["inside"] & ~a["pressing"] & ~a["held"]
    f_ins, f_press, f_hold = a["force"][inserting], a["force"][a["pressing"]], a["force"][a["held"]]

    def jitter(mask: np.ndarray) -> np.ndarray:
        """Per world whose phase `mask` lasted >= window steps: std of the TCP over its last `window` steps."""
        out = []
        for w in range(mask.shape[1]):
            idx = np.flatnonzero(mask[:, w])
            if len(idx) >= window:
                out.append(np.sqrt((a["tcp"][idx[-window:], w].std(0) ** 2).sum()))
        return np.array(out) if out else np.array([np.nan])

    j_press, j_hold = jitter(a["pressing"]), jitter(a["held"])

    def stat(f: np.ndarray, fn: Any) -> float | None:
        return float(fn(f)) if f.size else None
    row: dict[str, Any] = {
        "physics_dt": dt, "substeps": n,
        "success_rate": float(ok.mean()),
        "steps_to_success": [int(x) for x in first],
        "mean_steps_to_success": float(first[ok].mean()) if ok.any() else None,
        "force_insert_max_N": stat(f_ins, np.max), "force_insert_mean_N": stat(f_ins, np.mean),
        "force_press_max_N": stat(f_press, np.max), "force_press_mean_N": stat(f_press, np.mean),
        "force_press_std_N": stat(f_press, np.std),
        "force_hold_max_N": stat(f_hold, np.max), "force_hold_mean_N": stat(f_hold, np.mean),
        "jitter_press_mm_mean": float(np.nanmean(j_press) * 1e3),
        "jitter_press_mm_max": float(np.nanmax(j_press) * 1e3),
        "jitter_hold_mm_mean": float(np.nanmean(j_hold) * 1e3), "jitter_hold_mm_max": float(np.nanmax(j_hold) * 1e3),
        "jitter_worlds_press_hold": [int(np.isfinite(j_press).sum()), int(np.isfinite(j_hold).sum())],
        "any_nan": bool(a["nan"].any()),
        "env_steps_per_s": a["env_steps_per_s"],
        "compile_s": a["compile_s"],
    }
    if ref is not None:
        d = a["tcp"] - ref["tcp"]
        row["tcp_rms_vs_ref_mm"] = float(np.sqrt((d**2).sum(-1).mean()) * 1e3)
        row["tcp_max_vs_ref_mm"] = float(np.sqrt((d**2).sum(-1)).max() * 1e3)
    return row


def _plot(settings: list[tuple[float, int]], runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    for (dt, n), a, c in zip(settings, runs, colors, strict=False):
        t = np.arange(1, a["tcp"].shape[0] + 1)
        lab = f"{dt * 1e3:g} ms x {n}"
        for w in range(a["tcp"].shape[1]):
            kw = {"label": lab} if w == 0 else {}
            axes[0].plot(t, a["tcp"][:, w, 2] * 1e3, color=c, lw=1, **kw)
            axes[1].plot(t, a["force"][:, w], color=c, lw=1, **kw)
            if a["first"][w] > 0:
                axes[0].axvline(a["first"][w], color=c, lw=0.5, ls=":")
        ref = runs[0]["tcp"]
        axes[2].plot(t, np.sqrt(((a["tcp"] - ref) ** 2).sum(-1)).mean(1) * 1e3, color=c, label=lab)
    axes[0].set(xlabel="policy step (10 Hz)", ylabel="TCP z (mm)", title="TCP height (dotted: success)")
    axes[1].set(xlabel="policy step", ylabel="|tcp_force| (N)", title="external force, state[1:4]")
    axes[2].set(xlabel="policy step", ylabel="mm", title=f"TCP distance to the {settings[0][0] * 1e3:g} ms run")
    for ax in axes:
        ax.legend(fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", default=DEFAULT_SETTINGS,
                    help="comma-separated DTxSUBSTEPS; the first is the reference")
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100, help="policy steps per setting")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--jitter-window", type=int, default=10)
    ap.add_argument("--press-steps", type=int, default=20, help="expert steps after success before the hold")
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    args = ap.parse_args()
    try:
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass
    settings = _parse_settings(args.settings)
    tag = args.device_tag or jax.devices()[0].platform
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / f"physics_stability_{tag}.json"
    runs: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    for dt, n in settings:
        a = run_setting(dt, n, args.worlds, args.steps, args.seed, args.press_steps)
        runs.append(a)
        rows.append(summarize(dt, n, a, runs[0] if runs[0] is not a else None, args.jitter_window))
        print(rows[-1], flush=True)
        doc = {
            **header("physics_stability"),
            "task": "peg_insert",
            "impl": "mjx-warp",
            "worlds": args.worlds,
            "steps": args.steps,
            "seed": args.seed,
            "reference": f"{settings[0][0]}x{settings[0][1]}",
            "protocol": ("vmap(Env.step), no auto-reset; expert until first success (insert: steps with the peg tip "
                         f"below the board top), then {args.press_steps} more expert steps (press: seated; the "
                         "expert's 4 mm push is clipped by the safety-box floor at the seated pose), then zero "
                         "actions (hold); force = |state[1:4]|; "
                         f"jitter = norm of the per-axis std of the TCP position over the last {args.jitter_window} "
                         "steps of the phase; tcp_rms_vs_ref over all steps and worlds"),
            "rows": rows,
        }
        atomic_write_bytes(out, json.dumps(doc, indent=1).encode())
    _plot(settings, runs, RESULTS / "physics_stability.png")
    print(f"wrote {out}; total {time.perf_counter() - t_start:.1f} s", flush=True)


if __name__ == "__main__":
    try:
        main()
    except (ValueError, RuntimeError) as e:
        sys.exit(f"physics_stability: {e}")
