"""Do the wrist images stay the same under a copy's translation? Renders of truly translated scenes.

A SymmGrid copy k moves the TCP by D_k and keeps the wrist images (sigma(I) = I). That is exact for the world
in which the robot AND the task's objects (peg board; cable clip, guide post, string) moved by D_k while the
table, the light and the fixed camera stayed: the copy's world. This renders that world for D_k of the grid,
at states along the scripted expert's episodes, and compares each wrist image with the untranslated one
(`moved: robot + objects`). As a contrast, `moved: robot only` moves the arm and leaves the objects where
they were: what a copy would have to show if it stood for the same scene seen from a displaced robot (it
does not; the policy learns the target's place from the images). Grey levels 0-255, mujoco.Renderer (osmesa).

  MUJOCO_GL=osmesa python benchmarks/wrist_translation.py --tasks peg_insert,cable_route --K 27 --width 0.3
Writes benchmarks/results/wrist_translation_<device-tag>.json: per task, mode and camera, the mean and max over
offsets and states of the mean absolute difference, and the share of pixels differing by more than 8 levels.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import write_result  # noqa: E402

MODES = ("robot + objects", "robot only")
ROBOT_ROOT, ROBOT_BASE_GEOM = "fr3_link1", "fr3_base"  # the base is a world geom (assets/fr3.xml)


def expert_states(task: str, worlds: int, steps: tuple[int, ...], seed: int) -> np.ndarray:
    """qpos of `worlds` expert episodes at each of `steps` (policy steps after the reset): (worlds*len(steps), nq)."""
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.registry import get_task

    env = make_env(EnvConfig(task=task, cameras=(), impl="c"), num_worlds=worlds)
    expert = jax.vmap(get_task(task).expert)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(seed), worlds))
    key, out = jax.random.PRNGKey(seed + 1), []
    for t in range(max(steps) + 1):
        if t in steps:
            out.append(np.asarray(s.pipeline_state.qpos))
        key, k = jax.random.split(key)
        s = step(s, expert(s.info, jax.random.split(k, worlds)))
    return np.concatenate(out, 0)


def translated(m0: mujoco.MjModel, d: np.ndarray, mode: str) -> mujoco.MjModel:
    """A copy of the model with the robot (and in mode "robot + objects" every other body on the world) moved
    by d = (dx, dy) in the base plane; the table, light and cameras on the world body stay."""
    m = copy.deepcopy(m0)
    shift = np.array([d[0], d[1], 0.0])
    robot = m0.body(ROBOT_ROOT).id
    for b in range(1, m0.nbody):
        if m0.body_parentid[b] == 0 and (b == robot or mode == "robot + objects"):
            m.body_pos[b] += shift
    m.geom_pos[m0.geom(ROBOT_BASE_GEOM).id] += shift
    return m


def render_state(m: mujoco.MjModel, q: np.ndarray, r: mujoco.Renderer, cams: tuple[str, ...]) -> list[np.ndarray]:
    """Each camera's float RGB image of model m at joint positions q (at rest)."""
    data = mujoco.MjData(m)
    data.qpos[:] = q
    mujoco.mj_forward(m, data)
    out = []
    for c in cams:
        r.update_scene(data, camera=c)
        out.append(r.render().astype(np.float32))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="peg_insert,cable_route")
    ap.add_argument("--K", type=int, default=27)
    ap.add_argument("--width", type=float, default=0.3)
    ap.add_argument("--every", type=int, default=3, help="use every n-th grid branch on each axis")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--worlds", type=int, default=2, help="expert episodes")
    ap.add_argument("--steps", default="0,40,80", help="policy steps of each episode rendered")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device-tag", default="cpu")
    a = ap.parse_args(argv)
    from symmgrid_mjx.envs import EnvConfig, make_env
    from symmgrid_mjx.envs.registry import available_tasks
    from symmgrid_mjx.symmetry import grid_offsets

    tasks = [t for t in a.tasks.split(",") if t]
    if not tasks or any(t not in available_tasks() for t in tasks):
        ap.error(f"--tasks={a.tasks!r} is invalid; allowed: a comma-separated subset of "
                 f"{','.join(available_tasks())}")
    steps = tuple(int(x) for x in a.steps.split(","))
    off = grid_offsets(a.K, a.width)[:: a.every]
    offsets = np.array([(x, y) for x in off for y in off if (x, y) != (0.0, 0.0)])
    rows = []
    for task in tasks:
        env = make_env(EnvConfig(task=task, image_size=8), num_worlds=1)
        m0, cams = env.mj_model, env.cameras
        qs = expert_states(task, a.worlds, steps, a.seed)
        r0 = mujoco.Renderer(m0, a.res, a.res)
        ref = [render_state(m0, q, r0, cams) for q in qs]
        for mode in MODES:
            mae = np.zeros((len(offsets), len(qs), len(cams)))
            share = np.zeros_like(mae)
            for i, d in enumerate(offsets):
                m = translated(m0, d, mode)
                r = mujoco.Renderer(m, a.res, a.res)
                for j, q in enumerate(qs):
                    for c, (img, img0) in enumerate(zip(render_state(m, q, r, cams), ref[j], strict=True)):
                        diff = np.abs(img - img0).max(-1)
                        mae[i, j, c] = float(np.abs(img - img0).mean())
                        share[i, j, c] = float((diff > 8).mean())
                r.close()
            for c, cam in enumerate(cams):
                rows.append({"task": task, "mode": mode, "camera": cam, "offsets": len(offsets), "states": len(qs),
                             "mae_mean": float(mae[..., c].mean()), "mae_max": float(mae[..., c].max()),
                             "share_gt8_mean": float(share[..., c].mean()),
                             "share_gt8_max": float(share[..., c].max())})
                print(rows[-1], flush=True)
        r0.close()
    path = ROOT / "benchmarks" / "results" / f"wrist_translation_{a.device_tag}.json"
    write_result(path, "wrist_translation", {"K": a.K, "width": a.width, "every": a.every, "res": a.res,
                                             "steps": list(steps), "rows": rows})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
