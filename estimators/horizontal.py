"""Horizontal velocity slot and dead reckoning.

Every horizontal estimator fills the same slot: a horizontal velocity in the
world frame (ENU) and a position obtained by integrating it (dead reckoning,
as in the seed: "these velocities are integrated ... to estimate horizontal
position").  ``oracle`` takes a velocity measurement that already is the true
velocity plus noise (harness/sensors.py makes it); the optical-flow variants
come with the flow pipeline.
"""
from __future__ import annotations

import jax.numpy as jnp

from estimators.struct import pytree


@pytree
class HorizontalState:
    vel_xy_mps: jnp.ndarray   # (2,) world ENU
    pos_xy_m: jnp.ndarray     # (2,) world ENU, dead-reckoned
    age_s: jnp.ndarray        # () time since the last valid velocity


def init(pos_xy_m) -> HorizontalState:
    z = jnp.zeros((), pos_xy_m.dtype)
    return HorizontalState(vel_xy_mps=jnp.zeros(2, pos_xy_m.dtype), pos_xy_m=pos_xy_m, age_s=z)


def oracle_step(s: HorizontalState, vel_xy_meas, valid, dt_s) -> HorizontalState:
    """Take the measured velocity when valid, then integrate over dt_s."""
    vel = jnp.where(valid, vel_xy_meas, s.vel_xy_mps)
    age = jnp.where(valid, 0.0, s.age_s + dt_s)
    return HorizontalState(vel_xy_mps=vel, pos_xy_m=s.pos_xy_m + vel * dt_s, age_s=age)
