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

`--task cable_route` checks the cable-routing scene the same way (`run_cable_setting`; default settings
1 ms x 100 (the reference), 5, 2 and 10 ms): the cable expert until the cable is seated in the clip, 20
more expert steps (pressing at the box floor), then zero actions. Per setting: success and steps to
success; the cable's path (its axis' nodes, base frame) and its shape (nodes in the TCP frame) as RMS /
max against the reference; link-length error; penetration of the cable's contacts, the contacts per
world (MuJoCo C's collision on the recorded states; under Warp also the env's own buffer at each step's
last substep); the cable's energy (kinetic, bending springs; in the hold and against the reference); the
press force. `--impl c` runs the physics through MuJoCo C (fast on a CPU host).

    timeout 900 python benchmarks/physics_stability.py --task cable_route --impl c --device-tag cpu
Writes <results-dir>/physics_stability_cable_<device-tag>.json (no plot).

`--task object_relocation` (`run_relocation_setting`; default settings as the cable's): worlds alternate
forward and backward; the relocation expert until the ball rests in the goal tray, then zero actions. Per
setting: success and steps to success; the ball's path as RMS / max against the reference; the ball's
deepest penetration into the trays or the table (its sinkage) and into the fingers (the squeeze's
compression); the ball's slip in the hand while carried (its position in the TCP frame, std over the carry);
its speed at the end; contacts per world (MuJoCo C on the recorded states).

    timeout 900 python benchmarks/physics_stability.py --task object_relocation --impl c --device-tag cpu
Writes <results-dir>/physics_stability_relocation_<device-tag>.json (no plot).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from _common import atomic_write_bytes, header

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_SETTINGS = "0.002x50,0.005x20,0.01x10,0.02x5"
CABLE_SETTINGS = "0.001x100,0.005x20,0.002x50,0.01x10"




def _parse_settings(text: str) -> list[tuple[float, int]]:
    out = []
    for item in text.split(","):
        try:
            dt, n = item.split("x")
            out.append((float(dt), int(n)))
        except ValueError:
            raise ValueError(f"setting {item!r} is invalid; allowed: DTxSUBSTEPS, e.g. 0.005x20") from None
    return out


def run_setting(dt: float, substeps: int, worlds: int, steps: int, seed: int, press: int,
                impl: str = "warp") -> dict[str, Any]:
    """Roll out expert-then-hold for one setting; per-step host arrays plus timing."""
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.experts import peg_insert_expert
    from symmgrid_mjx.envs.tasks.peg_insert import HOLE_DEPTH

    t0 = time.perf_counter()
    env = make_env(EnvConfig(task="peg_insert", cameras=(), physics_dt=dt, substeps=substeps, impl=impl),
                   num_worlds=worlds)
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


def run_cable_setting(dt: float, substeps: int, worlds: int, steps: int, seed: int, press: int,
                      impl: str) -> dict[str, Any]:
    """The cable expert until seated, `press` more expert steps, then zero actions; per-step host arrays."""
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.experts import cable_route_expert
    from symmgrid_mjx.envs.tasks import cable_route as cr

    t0 = time.perf_counter()
    env = make_env(EnvConfig(task="cable_route", cameras=(), physics_dt=dt, substeps=substeps, impl=impl),
                   num_worlds=worlds)
    reset = jax.jit(jax.vmap(env.reset))
    expert = jax.vmap(lambda info, k: cable_route_expert(info, k))
    nodes_fn = jax.vmap(env.task.cable_nodes)
    warp_data = impl == "warp"

    @jax.jit
    def step(state: Any, held: jnp.ndarray, key: jax.Array) -> tuple[Any, jnp.ndarray, Any]:
        a = expert(state.info, jax.random.split(key, worlds))
        a = jnp.where(held[:, None], 0.0, a)
        state = jax.vmap(env.step)(state, a)
        impl_d = state.pipeline_state._impl
        con = (impl_d.nacon, impl_d.contact__worldid) if warp_data else ()
        return state, nodes_fn(state.pipeline_state), con

    s = reset(jax.random.split(jax.random.PRNGKey(seed), worlds))
    held = np.zeros(worlds, bool)
    first = np.full(worlds, -1)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("nodes", "tcp", "qpos", "qvel", "force", "success", "held",
                                                        "pressing", "inserting", "warp_contacts")}
    key = jax.random.PRNGKey(seed + 1)
    compile_s, t_loop = 0.0, 0.0
    for t in range(steps):
        key, k = jax.random.split(key)
        ts = time.perf_counter()
        s, nodes, con = step(s, jnp.asarray(held), k)
        st = np.asarray(s.obs["state"])
        if t == 0:
            compile_s = time.perf_counter() - t0
        else:
            t_loop += time.perf_counter() - ts
        succ = np.asarray(s.metrics["success"]) > 0
        rec["nodes"].append(np.asarray(nodes))
        rec["tcp"].append(np.asarray(s.info["tcp_pose"]))
        rec["qpos"].append(np.asarray(s.pipeline_state.qpos, np.float64))
        rec["qvel"].append(np.asarray(s.pipeline_state.qvel, np.float64))
        rec["force"].append(np.linalg.norm(st[:, 1:4], axis=1))
        rec["success"].append(succ)
        rec["held"].append(held.copy())
        rec["pressing"].append((first > 0) & ~held)
        x = np.asarray(s.info["cable_at_clip"])  # on the lips or between them, not yet seated
        rec["inserting"].append((first < 0) & ~succ & (np.abs(x[:, 0]) < cr.SLOT_HALF_WIDTH)
                                & (x[:, 2] < cr.LIP_TOP + cr.CABLE_RADIUS + 5e-4))
        if warp_data:
            n = int(np.asarray(con[0]).ravel()[0])
            rec["warp_contacts"].append(np.bincount(np.asarray(con[1])[:n], minlength=worlds)[:worlds])
        first[(first < 0) & succ] = t + 1
        held = held | ((first > 0) & (t + 1 - first >= press))
    arr: dict[str, Any] = {k: np.stack(v) for k, v in rec.items() if v}
    arr.update(first=first, compile_s=compile_s, env_steps_per_s=worlds * (steps - 1) / t_loop)
    arr.update(_cable_host_metrics(env, arr))
    return arr


def _cable_host_metrics(env: Any, a: dict[str, Any]) -> dict[str, np.ndarray]:
    """MuJoCo C on the recorded states (steps, worlds): the cable's deepest contact penetration (m), the
    contacts per world, the cable's kinetic, bending-spring and gravity energy (J)."""
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    cable_geoms = {g for g in range(m.ngeom) if m.geom(g).name.startswith("tool/")}
    bodies = [b for b in range(m.nbody) if m.body(b).name.startswith("tool/")]
    springs = [j for j in range(m.njnt) if m.joint(j).name.startswith("tool/bend")]
    g = -float(m.opt.gravity[2])
    steps, worlds = a["qpos"].shape[:2]
    out = {k: np.zeros((steps, worlds)) for k in ("penetration", "contacts", "kinetic", "spring", "gravity")}
    vel = np.zeros(6)
    for t in range(steps):
        for w in range(worlds):
            d.qpos[:], d.qvel[:] = a["qpos"][t, w], a["qvel"][t, w]
            mujoco.mj_forward(m, d)
            out["contacts"][t, w] = d.ncon
            dist = [c.dist for c in d.contact[: d.ncon] if c.geom1 in cable_geoms or c.geom2 in cable_geoms]
            out["penetration"][t, w] = max(0.0, -min(dist)) if dist else 0.0
            ke = pe = 0.0
            for b in bodies:
                mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, vel, 0)
                om, v = vel[:3], vel[3:] + np.cross(vel[:3], d.xipos[b] - d.xpos[b])
                rot = d.ximat[b].reshape(3, 3)
                ke += 0.5 * m.body_mass[b] * v @ v + 0.5 * om @ (rot @ np.diag(m.body_inertia[b]) @ rot.T) @ om
                pe += m.body_mass[b] * g * d.xipos[b, 2]
            out["kinetic"][t, w], out["gravity"][t, w] = ke, pe
            out["spring"][t, w] = sum(0.5 * m.jnt_stiffness[j] * d.qpos[m.jnt_qposadr[j]] ** 2 for j in springs)
    return out


def summarize_cable(dt: float, n: int, a: dict[str, Any], ref: dict[str, Any] | None) -> dict[str, Any]:
    first, hold, press = a["first"], a["held"], a["pressing"]
    ok = first > 0
    links = np.linalg.norm(np.diff(a["nodes"], axis=2), axis=-1)[..., 1:]  # (steps, worlds, links)
    pen = a["penetration"]

    def stat(x: np.ndarray, fn: Any, scale: float = 1.0) -> float | None:
        return float(fn(x) * scale) if x.size else None

    row: dict[str, Any] = {
        "physics_dt": dt, "substeps": n,
        "success_rate": float(ok.mean()),
        "steps_to_success": [int(x) for x in first],
        "mean_steps_to_success": float(first[ok].mean()) if ok.any() else None,
        "link_length_err_max_um": float(np.abs(links - links[0, 0, 0]).max() * 1e6),
        "penetration_max_mm": float(pen.max() * 1e3),
        "penetration_mean_in_contact_mm": stat(pen[pen > 0], np.mean, 1e3),
        "penetration_hold_max_mm": stat(pen[hold], np.max, 1e3),
        "contacts_per_world_max_c": int(a["contacts"].max()),
        "contacts_per_world_mean_c": float(a["contacts"].mean()),
        "contacts_per_world_max_warp": int(a["warp_contacts"].max()) if "warp_contacts" in a else None,
        "cable_kinetic_max_uJ": float(a["kinetic"].max() * 1e6),
        "cable_kinetic_hold_max_uJ": stat(a["kinetic"][hold], np.max, 1e6),
        "cable_kinetic_last_max_uJ": float(a["kinetic"][-1].max() * 1e6),
        "cable_spring_hold_mean_uJ": stat(a["spring"][hold], np.mean, 1e6),
        "force_insert_max_N": stat(a["force"][a["inserting"]], np.max),
        "insert_steps_sampled": int(a["inserting"].sum()),
        "force_press_max_N": stat(a["force"][press], np.max),
        "any_nan": bool(~np.isfinite(a["qpos"]).all() or ~np.isfinite(a["nodes"]).all()),
        "env_steps_per_s": a["env_steps_per_s"],
        "compile_s": a["compile_s"],
    }
    if ref is not None:
        dn = np.sqrt(((a["nodes"] - ref["nodes"]) ** 2).sum(-1))
        row["cable_rms_vs_ref_mm"] = float(np.sqrt((dn**2).mean()) * 1e3)
        row["cable_max_vs_ref_mm"] = float(dn.max() * 1e3)
        ds = ((_in_tcp_frame(a) - _in_tcp_frame(ref)) ** 2).sum(-1)
        row["cable_shape_rms_vs_ref_mm"] = float(np.sqrt(ds.mean()) * 1e3)
        row["cable_spring_vs_ref_uJ_mean_abs"] = float(np.abs(a["spring"] - ref["spring"]).mean() * 1e6)
        # The cable's own energy (kinetic + bending; gravity just follows the arm's pose) against the reference's.
        e, e_ref = a["kinetic"] + a["spring"], ref["kinetic"] + ref["spring"]
        row["cable_energy_vs_ref_uJ_mean_abs"] = float(np.abs(e - e_ref).mean() * 1e6)
        row["cable_energy_vs_ref_uJ_max_abs"] = float(np.abs(e - e_ref).max() * 1e6)
        row["tcp_rms_vs_ref_mm"] = float(np.sqrt(((a["tcp"][..., :3] - ref["tcp"][..., :3]) ** 2).sum(-1).mean()) * 1e3)
    return row


def _in_tcp_frame(a: dict[str, Any]) -> np.ndarray:
    """The cable's nodes in the TCP frame (steps, worlds, nodes, 3): its shape, the arm's motion taken out."""
    from scipy.spatial.transform import Rotation

    tcp = a["tcp"]
    rot = Rotation.from_quat(tcp[..., 3:].reshape(-1, 4)).as_matrix().reshape(tcp.shape[:-1] + (3, 3))
    return np.einsum("swji,swnj->swni", rot, a["nodes"] - tcp[..., None, :3])


def main_cable(args: argparse.Namespace, settings: list[tuple[float, int]], tag: str, results: Path) -> None:
    sweep(settings, lambda dt, n: run_cable_setting(dt, n, args.worlds, args.steps, args.seed, args.press_steps,
                                                    args.impl),
          summarize_cable, results / f"physics_stability_cable_{tag}.json", {
              "task": "cable_route", "impl": args.impl, "worlds": args.worlds, "steps": args.steps, "seed": args.seed,
              "protocol": ("vmap(Env.step), no auto-reset; cable expert until the cable is seated, then "
                           f"{args.press_steps} more expert steps (press: at the box floor), then zero actions "
                           "(hold); the cable = its axis' nodes (TCP, each link's root, the free end); penetration, "
                           "contacts and energies from MuJoCo C on the states recorded at each policy step; insert = "
                           "steps with the cable on or between the lips before it is seated (force = |state[1:4]|)")})


def sweep(settings: list[tuple[float, int]], run: Callable[[float, int], dict[str, Any]],
          summarize_fn: Callable[..., dict[str, Any]], out: Path, fields: dict[str, Any]) -> list[dict[str, Any]]:
    """Run every (dt, substeps) setting, each summarised against the first (the reference); the JSON is
    rewritten atomically after each one. Returns the runs' arrays."""
    runs: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    for dt, n in settings:
        a = run(dt, n)
        runs.append(a)
        rows.append(summarize_fn(dt, n, a, runs[0] if runs[0] is not a else None))
        print(rows[-1], flush=True)
        doc = {**header("physics_stability"), **fields, "reference": f"{settings[0][0]}x{settings[0][1]}",
               "rows": rows}
        atomic_write_bytes(out, json.dumps(doc, indent=1).encode())
    print(f"wrote {out}; total {time.perf_counter() - t_start:.1f} s", flush=True)
    return runs


def run_relocation_setting(dt: float, substeps: int, worlds: int, steps: int, seed: int, impl: str) -> dict[str, Any]:
    """The relocation expert (worlds on alternate trays) until the ball rests in the goal tray, then zero
    actions; per-step host arrays."""
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.experts import object_relocation_expert

    t0 = time.perf_counter()
    env = make_env(EnvConfig(task="object_relocation", cameras=(), physics_dt=dt, substeps=substeps, impl=impl),
                   num_worlds=worlds)
    expert = jax.vmap(lambda info, k: object_relocation_expert(info, k))

    @jax.jit
    def step(state: Any, held: jnp.ndarray, key: jax.Array) -> Any:
        a = jnp.where(held[:, None], 0.0, expert(state.info, jax.random.split(key, worlds)))
        return jax.vmap(env.step)(state, a)

    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), worlds), jnp.arange(worlds) % 2)
    first = np.full(worlds, -1)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("ball", "tcp", "qpos", "qvel", "success", "carried")}
    key = jax.random.PRNGKey(seed + 1)
    compile_s, t_loop = 0.0, 0.0
    for t in range(steps):
        key, k = jax.random.split(key)
        ts = time.perf_counter()
        s = step(s, jnp.asarray(first > 0), k)
        ball = np.asarray(s.info["ball_pos"])
        if t == 0:
            compile_s = time.perf_counter() - t0
        else:
            t_loop += time.perf_counter() - ts
        succ = np.asarray(s.metrics["success"]) > 0
        tcp = np.asarray(s.info["tcp_pose"])
        rec["ball"].append(ball)
        rec["tcp"].append(tcp)
        rec["qpos"].append(np.asarray(s.pipeline_state.qpos, np.float64))
        rec["qvel"].append(np.asarray(s.pipeline_state.qvel, np.float64))
        rec["success"].append(succ)
        # Carried: closed on the ball and clear of the trays' walls (its bottom 5 mm above their top).
        rec["carried"].append((np.asarray(s.info["gripper_cmd"]) == 0) & (ball[:, 2] > 0.042 + 0.03 + 0.02 + 0.005))
        first[(first < 0) & succ] = t + 1
    arr: dict[str, Any] = {k: np.stack(v) for k, v in rec.items()}
    arr.update(first=first, compile_s=compile_s, env_steps_per_s=worlds * (steps - 1) / t_loop)
    arr.update(_relocation_host_metrics(env, arr))
    return arr


def _relocation_host_metrics(env: Any, a: dict[str, Any]) -> dict[str, np.ndarray]:
    """MuJoCo C on the recorded states (steps, worlds): the ball's deepest penetration into the world (trays,
    table) and into the fingers (m), the contacts per world."""
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    ball = m.geom("ball").id
    fingers = {g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.endswith("_finger")}
    steps, worlds = a["qpos"].shape[:2]
    out = {k: np.zeros((steps, worlds)) for k in ("pen_world", "pen_fingers", "contacts")}
    for t in range(steps):
        for w in range(worlds):
            d.qpos[:], d.qvel[:] = a["qpos"][t, w], a["qvel"][t, w]
            mujoco.mj_forward(m, d)
            out["contacts"][t, w] = d.ncon
            for c in d.contact[: d.ncon]:
                if ball in (c.geom1, c.geom2):
                    other = c.geom2 if c.geom1 == ball else c.geom1
                    key = "pen_fingers" if other in fingers else "pen_world"
                    out[key][t, w] = max(out[key][t, w], -c.dist)
    return out


def summarize_relocation(dt: float, n: int, a: dict[str, Any], ref: dict[str, Any] | None) -> dict[str, Any]:
    from scipy.spatial.transform import Rotation

    first, carried = a["first"], a["carried"]
    ok = first > 0
    tcp = a["tcp"]
    rot = Rotation.from_quat(tcp[..., 3:].reshape(-1, 4)).as_matrix().reshape(tcp.shape[:-1] + (3, 3))
    in_hand = np.einsum("swji,swj->swi", rot, a["ball"] - tcp[..., :3])
    slip = [np.linalg.norm(in_hand[carried[:, w], w].std(0)) for w in range(carried.shape[1]) if carried[:, w].any()]
    speed_end = np.linalg.norm(a["qvel"][-1][:, -6:-3], axis=1)
    row: dict[str, Any] = {
        "physics_dt": dt, "substeps": n,
        "success_rate": float(ok.mean()),
        "steps_to_success": [int(x) for x in first],
        "mean_steps_to_success": float(first[ok].mean()) if ok.any() else None,
        "ball_world_penetration_max_mm": float(a["pen_world"].max() * 1e3),
        "ball_finger_penetration_max_mm": float(a["pen_fingers"].max() * 1e3),
        "ball_finger_penetration_carry_mean_mm": float(a["pen_fingers"][carried].mean() * 1e3) if carried.any()
        else None,
        "ball_slip_in_hand_carry_max_mm": float(max(slip) * 1e3) if slip else None,
        "ball_speed_end_max_mm_s": float(speed_end.max() * 1e3),
        "contacts_per_world_max_c": int(a["contacts"].max()),
        "contacts_per_world_mean_c": float(a["contacts"].mean()),
        "any_nan": bool(~np.isfinite(a["qpos"]).all()),
        "env_steps_per_s": a["env_steps_per_s"],
        "compile_s": a["compile_s"],
    }
    if ref is not None:
        db = np.linalg.norm(a["ball"] - ref["ball"], axis=-1)
        row["ball_rms_vs_ref_mm"] = float(np.sqrt((db**2).mean()) * 1e3)
        row["ball_max_vs_ref_mm"] = float(db.max() * 1e3)
        row["ball_final_vs_ref_max_mm"] = float(db[-1].max() * 1e3)
        row["tcp_rms_vs_ref_mm"] = float(np.sqrt(((tcp[..., :3] - ref["tcp"][..., :3]) ** 2).sum(-1).mean()) * 1e3)
    return row


def main_relocation(args: argparse.Namespace, settings: list[tuple[float, int]], tag: str, results: Path) -> None:
    sweep(settings, lambda dt, n: run_relocation_setting(dt, n, args.worlds, args.steps, args.seed, args.impl),
          summarize_relocation, results / f"physics_stability_relocation_{tag}.json", {
              "task": "object_relocation", "impl": args.impl, "worlds": args.worlds, "steps": args.steps,
              "seed": args.seed,
              "protocol": ("vmap(Env.step), no auto-reset; worlds alternate forward and backward; the relocation "
                           "expert until success (the ball resting in the goal tray, fingers open), then zero "
                           "actions (hold); penetrations and contacts from MuJoCo C on the states recorded at each "
                           "policy step; carry = gripper closed, the ball's bottom 5 mm above the walls' top; slip = "
                           "norm of the per-axis std of the ball's position in the TCP frame over a world's carry")})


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
    ap.add_argument("--task", default="peg_insert", choices=("peg_insert", "cable_route", "object_relocation"))
    ap.add_argument("--impl", default="warp", choices=("warp", "c"), help="EnvConfig.impl of the physics")
    ap.add_argument("--settings", default=None,
                    help=f"comma-separated DTxSUBSTEPS; the first is the reference (default {DEFAULT_SETTINGS}; "
                         f"cable_route, object_relocation: {CABLE_SETTINGS})")
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100, help="policy steps per setting")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--jitter-window", type=int, default=10)
    ap.add_argument("--press-steps", type=int, default=20, help="expert steps after success before the hold")
    ap.add_argument("--device-tag", default=None, help="file suffix; default from the JAX device")
    ap.add_argument("--results-dir", default=str(RESULTS), help="where the JSON (and the peg plot) go")
    args = ap.parse_args()
    try:
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass
    cable = args.task == "cable_route"
    settings = _parse_settings(args.settings or (DEFAULT_SETTINGS if args.task == "peg_insert" else CABLE_SETTINGS))
    tag = args.device_tag or jax.devices()[0].platform
    results = Path(args.results_dir)
    results.mkdir(parents=True, exist_ok=True)
    if cable:
        main_cable(args, settings, tag, results)
        return
    if args.task == "object_relocation":
        main_relocation(args, settings, tag, results)
        return
    runs = sweep(
        settings, lambda dt, n: run_setting(dt, n, args.worlds, args.steps, args.seed, args.press_steps, args.impl),
        lambda dt, n, a, ref: summarize(dt, n, a, ref, args.jitter_window), results / f"physics_stability_{tag}.json", {
            "task": "peg_insert", "impl": "mjx-warp" if args.impl == "warp" else "mujoco-c", "worlds": args.worlds,
            "steps": args.steps, "seed": args.seed,
            "protocol": ("vmap(Env.step), no auto-reset; expert until first success (insert: steps with the peg tip "
                         f"below the board top), then {args.press_steps} more expert steps (press: seated; the "
                         "expert's 4 mm push is clipped by the safety-box floor at the seated pose), then zero "
                         "actions (hold); force = |state[1:4]|; "
                         f"jitter = norm of the per-axis std of the TCP position over the last {args.jitter_window} "
                         "steps of the phase; tcp_rms_vs_ref over all steps and worlds")})
    _plot(settings, runs, results / "physics_stability.png")


if __name__ == "__main__":
    try:
        main()
    except (ValueError, RuntimeError) as e:
        sys.exit(f"physics_stability: {e}")
