"""Which arm links each camera sees over the safety box: could the render leave the arm out?

The arm links' visual capsules (geom group 1) are 13 of the peg scene's 23 geoms. If the wrist cameras
never saw them, rendering without group 1 would give the same wrist images with a smaller BVH. This
puts the TCP at every corner of the task's safety box (2^6 poses: x, y, z, rx, ry, rz at their limits,
joint angles by IK), renders each camera's segmentation with mujoco.Renderer (osmesa) and counts the
pixels that show a group-1 geom. It also checks the env's hidden-geom culling (`envs/culling.py`) for
the task's cameras in each pose: whether the guard proves the culled geoms (the links, not the base) out
of reach, and that no pixel of a culled geom shows where it does. Writes
benchmarks/results/wrist_visibility.json.

  MUJOCO_GL=osmesa python benchmarks/wrist_visibility.py --res 128
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import atomic_write_json, header  # noqa: E402

from symmgrid_mjx.envs import EnvConfig, culling, make_env  # noqa: E402
from symmgrid_mjx.robot import fr3, serl  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="peg_insert")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "wrist_visibility.json"))
    a = ap.parse_args(argv)
    env = make_env(EnvConfig(task=a.task, image_size=8), num_worlds=1)  # the task's cameras, culling on
    m, p = env.mj_model, env.params
    culled = env.culled_geoms
    task_cams = [m.camera(c).id for c in env.cameras]
    normals = jnp.asarray(culling.camera_normals(m, task_cams))
    guard = {"culled_geoms": sorted({m.body(m.geom_bodyid[g]).name for g in culled}), "poses_guard_holds": 0,
             "culled_pixels_where_guard_holds": 0}
    d = mujoco.MjData(m)
    renderer = mujoco.Renderer(m, a.res, a.res)
    renderer.enable_segmentation_rendering()
    arm = set(np.flatnonzero(m.geom_group == 1).tolist())
    cams = [m.camera(i).name for i in range(m.ncam)]
    rows = {c: {"max_arm_pixels": 0, "poses_with_arm": 0, "bodies": set()} for c in cams}
    lo, hi = np.asarray(p.box_low), np.asarray(p.box_high)
    corners = list(itertools.product(*[(lo[i], hi[i]) for i in range(6)]))
    for c6 in corners:
        pose7 = serl.pose6_to_pose7(jnp.asarray(c6, jnp.float32))
        q = fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), jnp.asarray(env.q_reset), iters=100)
        d.qpos[:] = m.qpos0
        d.qpos[env.ids.arm_qpos] = np.asarray(q)
        mujoco.mj_forward(m, d)
        holds = culled.size > 0 and bool(culling.hidden(
            m.geom_type[culled], jnp.asarray(m.geom_size[culled]), normals, jnp.asarray(d.geom_xpos[culled]),
            jnp.asarray(d.geom_xmat[culled].reshape(-1, 3, 3)), jnp.asarray(d.cam_xpos[task_cams]),
            jnp.asarray(d.cam_xmat[task_cams].reshape(-1, 3, 3))))
        guard["poses_guard_holds"] += int(holds)
        for cam in cams:
            renderer.update_scene(d, camera=cam)
            seg = renderer.render()[..., 0]
            hits = [g for g in np.unique(seg).tolist() if g in arm]
            n = int(sum((seg == g).sum() for g in hits))
            r = rows[cam]
            r["max_arm_pixels"] = max(r["max_arm_pixels"], n)
            r["poses_with_arm"] += int(n > 0)
            r["bodies"] |= {m.body(m.geom_bodyid[g]).name for g in hits}
            if holds and m.camera(cam).id in task_cams:
                guard["culled_pixels_where_guard_holds"] += int(np.isin(seg, culled).sum())
    out = {**header("wrist_visibility"), "task": a.task, "resolution": a.res, "poses": len(corners),
           "arm_geoms": len(arm), "geoms": m.ngeom,
           "cameras": {c: {**r, "bodies": sorted(r["bodies"])} for c, r in rows.items()},
           "culling": {"task_cameras": list(env.cameras), **guard}}
    atomic_write_json(Path(a.out), out)
    for c, r in out["cameras"].items():
        print(f"{c}: arm visible in {r['poses_with_arm']}/{len(corners)} corner poses, "
              f"max {r['max_arm_pixels']} px of {a.res * a.res}, bodies {r['bodies']}")
    print(f"culling for {list(env.cameras)}: culls {guard['culled_geoms']}; the guard holds in "
          f"{guard['poses_guard_holds']}/{len(corners)} corner poses, culled-geom pixels there: "
          f"{guard['culled_pixels_where_guard_holds']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
