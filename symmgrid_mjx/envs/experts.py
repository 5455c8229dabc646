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


def cable_route_expert(info: dict[str, Any], rng: jax.Array, noise: float = 0.0) -> jnp.ndarray:
    """Carry the cable over the clip at the target yaw, line the cable up with the slot, then press it in.

    Far from the clip it servos the TCP to SERL's target position (hovering above it); near it, it servos
    the cable itself: the lateral offset of the cable in the clip (`cable_at_clip`, clip frame) is
    removed by moving the TCP across the slot, and once it is lined up it presses down to the box floor.
    """
    from symmgrid_mjx.envs.tasks import cable_route as cr

    task = serl.CABLE_ROUTE
    tcp = info["tcp_pose"]
    target = info["target_pose"]
    x = info["cable_at_clip"]  # clip frame: x across the slot, y along it, z up from the seat
    rot_c = info["clip_rot"]
    across, along = rot_c[:, 0], rot_c[:, 1]
    e = target[:3] - tcp[:3]
    rot_err = fr3.rot_error(serl.quat_xyzw_to_mat(tcp[3:]), serl.quat_xyzw_to_mat(target[3:]))
    near = (jnp.abs(jnp.dot(e, across)) < 0.01) & (jnp.abs(jnp.dot(e, along)) < 0.01)
    # Across the slot: the cable's own offset once near (the nut's pull bends it a little), else the target's.
    e_across = jnp.where(near, -x[0], jnp.dot(e, across))
    aligned = near & (jnp.abs(x[0]) < 0.0015) & (jnp.abs(jnp.dot(e, along)) < 0.003) & (jnp.abs(rot_err[2]) < 0.05)
    entering = near & (jnp.abs(x[0]) < cr.SLOT_HALF_WIDTH) & (x[2] < cr.LIP_TOP + 0.002)
    hover = target[2] + 0.015
    z_goal = jnp.where(aligned | entering, target[2] - 0.005, hover)
    dpos = across * e_across + along * jnp.dot(e, along)
    dpos = dpos.at[2].set(z_goal - tcp[2])
    a_base = jnp.clip(jnp.concatenate([dpos / task.action_scale[0], rot_err / task.action_scale[1]]), -1.0, 1.0)
    a = _to_policy_action(a_base, tcp)
    if noise > 0:
        a = jnp.clip(a + noise * jax.random.normal(rng, a.shape), -1.0, 1.0)
    return a[: task.action_dim]



def object_relocation_expert(info: dict[str, Any], rng: jax.Array, noise: float = 0.0) -> jnp.ndarray:
    """Grasp the ball, lift it over the walls, carry it over the goal tray (`info["task_id"]`'s other tray),
    lower and release it, then back off upwards; forward and backward alike.

    Stateless: the phase is read off the privileged state. Held (the gripper commanded closed, the ball
    between the pads): lift to the carry height, then move; over the goal, lower and open. Closed but not
    holding: open and rise. Open, the ball over the goal tray: rise and wait for it to rest. Open, elsewhere:
    servo the TCP over the ball, descend once lined up, close at the bottom. The gripper dimension is +-1
    (SERL's binary logic makes a repeated command no command, so only real toggles cost the penalty).
    """
    from symmgrid_mjx.envs.tasks import object_relocation as orl

    task = serl.OBJECT_RELOCATION
    tcp, ball = info["tcp_pose"], info["ball_pos"]
    goal_xy = info["tray_centres"][(info["task_id"] + 1) % orl.NUM_TRAYS, :2]
    low = task.target_pose[2] + task.box_low_offset[2]  # the lowest TCP the safety box allows
    z_grasp, z_release, z_hover, z_carry = low, low + 0.025, low + 0.05, low + 0.07
    grasp_point = tcp[:3].at[2].add(orl.FLOOR_Z + orl.BALL_RADIUS - low)  # the ball's centre when grasped
    closed = info["gripper_cmd"] < 0.5 * fr3.FINGER_MAX
    held = closed & (jnp.linalg.norm(ball - grasp_point) < 0.015)
    over_goal = jnp.all(jnp.abs(ball[:2] - goal_xy) <= jnp.asarray(orl.TRAY_INNER_HALF) - orl.BALL_RADIUS)

    # Held: carry. xy moves only once the ball clears the walls; over the goal's centre, lower and release.
    e_goal = goal_xy - ball[:2]
    at_goal = jnp.linalg.norm(e_goal) < 0.008
    high = tcp[2] > z_carry - 0.012
    carry_xy = jnp.where(high | at_goal, e_goal, 0.0)
    carry_z = jnp.where(at_goal, z_release, z_carry)
    release = at_goal & (tcp[2] < z_release + 0.006)
    # Free: line up over the ball, descend, close at the bottom.
    e_ball = ball[:2] - tcp[:2]
    lined_up = jnp.linalg.norm(e_ball) < jnp.where(tcp[2] < z_hover - 0.01, 0.008, 0.004)
    grasp = lined_up & (tcp[2] < z_grasp + 0.004)
    fetch_z = jnp.where(lined_up, z_grasp - 0.005, z_hover)

    xy = jnp.where(held, carry_xy, jnp.where(closed | over_goal, 0.0, e_ball))
    z_goal = jnp.where(held, carry_z, jnp.where(closed | over_goal, z_hover, fetch_z))
    want_open = jnp.where(held, release, jnp.where(closed, True, over_goal | ~grasp))
    rot_err = fr3.rot_error(serl.quat_xyzw_to_mat(tcp[3:]), serl.euler_xyz_to_mat(jnp.asarray(task.target_pose[3:])))
    dpos = jnp.concatenate([xy, (z_goal - tcp[2])[None]])
    a_base = jnp.clip(jnp.concatenate([dpos / task.action_scale[0], rot_err / task.action_scale[1]]), -1.0, 1.0)
    a = _to_policy_action(a_base, tcp)
    if noise > 0:
        a = jnp.clip(a + noise * jax.random.normal(rng, a.shape), -1.0, 1.0)
    return jnp.concatenate([a, jnp.where(want_open, 1.0, -1.0)[None]])
