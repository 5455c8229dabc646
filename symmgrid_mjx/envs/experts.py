"""Scripted privileged-state experts, in SERL's action space (EE-frame actions through RelativeFrame).

Owns one pure, jittable `expert(state_info, rng) -> action` per task, reading the privileged `info`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from symmgrid_mjx.robot import fr3, serl


def _to_policy_action(a_base: jnp.ndarray, tcp7: jnp.ndarray) -> jnp.ndarray:
    """Invert RelativeFrame's adjoint and scale (not clip) into [-1, 1], keeping the direction."""
    a_ee = serl.serl_adjoint_inv(tcp7) @ a_base
    return a_ee / jnp.maximum(1.0, jnp.max(jnp.abs(a_ee)))


def peg_insert_expert(info: dict[str, Any], rng: jax.Array, noise: float = 0.0) -> jnp.ndarray:
    """Hover above the hole, align xy and yaw, then descend and push in."""
    task = serl.PEG_INSERT
    tcp = info["tcp_pose"]
    tip, hole = info["peg_tip"], info["hole_bottom"]
    target_rot = serl.quat_xyzw_to_mat(info["target_pose"][3:])
    rot = serl.quat_xyzw_to_mat(tcp[3:])
    e_xy = hole[:2] - tip[:2]
    rot_err = fr3.rot_error(rot, target_rot)
    aligned = (jnp.linalg.norm(e_xy) < 0.0015) & (jnp.abs(rot_err[2]) < 0.05)
    inside = tip[2] < hole[2] + 0.025  # below the board top: keep going down
    hover = hole[2] + 0.025 + 0.008
    tip_goal_z = jnp.where(aligned | inside, hole[2] - 0.004, hover)
    dpos = jnp.concatenate([e_xy, (tip_goal_z - tip[2])[None]])
    a_base = jnp.concatenate([dpos / task.action_scale[0], rot_err / task.action_scale[1]])
    a_base = jnp.clip(a_base, -1.0, 1.0)
    a = _to_policy_action(a_base, tcp)
    if noise > 0:
        a = jnp.clip(a + noise * jax.random.normal(rng, a.shape), -1.0, 1.0)
    return a[: task.action_dim]


def peg_reach_expert(info: dict[str, Any], rng: jax.Array, noise: float = 0.0) -> jnp.ndarray:
    """Straight to the reach goal (see tasks.peg_insert.PegReachTask), holding the orientation."""
    from symmgrid_mjx.envs.tasks.peg_insert import PegReachTask

    task = serl.PEG_REACH
    tcp = info["tcp_pose"]
    goal = info["reset_pose"][:3] + jnp.asarray(PegReachTask.GOAL_OFFSET)
    rot_err = fr3.rot_error(serl.quat_xyzw_to_mat(tcp[3:]), serl.quat_xyzw_to_mat(info["reset_pose"][3:]))
    a_base = jnp.clip(jnp.concatenate([(goal - tcp[:3]) / task.action_scale[0], rot_err / task.action_scale[1]]),
                      -1.0, 1.0)
    a = _to_policy_action(a_base, tcp)
    if noise > 0:
        a = jnp.clip(a + noise * jax.random.normal(rng, a.shape), -1.0, 1.0)
    return a[: task.action_dim]
