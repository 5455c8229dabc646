"""The F/T readout: the observation's `tcp_force`/`tcp_torque` from the flange sensor, as SERL's server sends it.

One pure, jittable function shared by the MJX env (`envs.base.Env`, traced inside its jitted step) and
the fake robot (`fake_robot.sim`, jitted there on host arrays), so simulation and robot server report
the same wrench for the same physics state.

SERL's franka_server.py `_set_currpos` sends `force = K_F_ext_hat_K[:3]`, `torque = K_F_ext_hat_K[3:]`.
libfranka (include/franka/robot_state.h, `K_F_ext_hat_K`): the estimated external wrench acting on the
stiffness frame K, expressed in K, "forces applied by the robot to the environment are positive". K is the
end-effector frame by default (`EE_T_K` identity; SERL sets no other), the frame of the reported `pose`
(`O_T_EE`): our `tcp` site. So the wrench is taken about the TCP, rotated into the TCP frame, and negated.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np


def external_wrench(
    f_sensor: Any,
    t_sensor: Any,
    flange_rot: Any,
    flange_pos: Any,
    tcp_rot: Any,
    tcp_pos: Any,
    hand_mass: float,
    hand_com_local: Any,
    gravity: Any,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """SERL's `force`/`torque`: libfranka's `K_F_ext_hat_K` (robot on environment, about and in the TCP frame).

    `f_sensor`, `t_sensor` (3,): MuJoCo's `force`/`torque` sensor at the flange site, in the site frame
    (what the hand subtree exerts on the flange); `flange_rot` (3, 3), `flange_pos` (3,): that site's pose
    in the base frame; `tcp_rot`, `tcp_pos`: the `tcp` site's. Model constants (host values): `hand_mass`,
    the hand subtree's mass (tool and fingers included); `hand_com_local` (3,), its centre of mass in the
    flange frame; `gravity` (3,), the model's gravity vector. The sensor reads the hand's weight plus the
    contact load, so the weight (and its moment about the flange) is removed, leaving the load the hand
    passes to the flange: the wrench the robot applies to the environment. Returns float32 (force,
    torque), (3,) each, in the TCP frame, the torque about the TCP.
    """
    weight = jnp.asarray(hand_mass * np.asarray(gravity, np.float64), jnp.float32)  # rounded once
    rot = jnp.asarray(flange_rot)
    com = rot @ jnp.asarray(hand_com_local, jnp.float32)
    # Environment on the hand, base frame, about the flange.
    force = -(rot @ jnp.asarray(f_sensor)) - weight
    torque = -(rot @ jnp.asarray(t_sensor)) - jnp.cross(com, weight)
    # About the TCP: tau_tcp = tau_flange + (p_flange - p_tcp) x f.
    torque = torque + jnp.cross(jnp.asarray(flange_pos) - jnp.asarray(tcp_pos), force)
    rt = jnp.swapaxes(jnp.asarray(tcp_rot), -1, -2)
    return -(rt @ force), -(rt @ torque)
