"""The flange F/T readout: the observation's `tcp_force`/`tcp_torque` from the flange sensor.

One pure, jittable function shared by the MJX env (`envs.base.Env`, traced inside its jitted step) and
the fake robot (`fake_robot.sim`, jitted there on host arrays), so simulation and robot server report
the same wrench for the same physics state.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np


def external_wrench(
    f_sensor: Any,
    t_sensor: Any,
    flange_rot: Any,
    hand_mass: float,
    hand_com_local: Any,
    gravity: Any,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """External wrench on the hand in the base frame (environment on robot, the hand's weight removed).

    `f_sensor`, `t_sensor` (3,): MuJoCo's `force`/`torque` sensor at the flange site, in the site frame
    (what the hand subtree exerts on the flange); `flange_rot` (3, 3): that site's rotation in the base
    frame. Model constants (host values): `hand_mass`, the hand subtree's mass (tool and fingers
    included); `hand_com_local` (3,), its centre of mass in the flange frame; `gravity` (3,), the model's
    gravity vector. The sensor reads the hand's weight plus the contact load, so the weight (and its
    moment about the flange) is subtracted and the sign flipped. Returns float32 (force, torque), (3,) each.
    """
    weight = jnp.asarray(hand_mass * np.asarray(gravity, np.float64), jnp.float32)  # rounded once
    rot = jnp.asarray(flange_rot)
    com = rot @ jnp.asarray(hand_com_local, jnp.float32)
    force = -(rot @ jnp.asarray(f_sensor)) - weight
    torque = -(rot @ jnp.asarray(t_sensor)) - jnp.cross(com, weight)
    return force, torque
