"""Planar walls: Hertz-Mindlin contacts between spheres and half-spaces.

A wall is a sphere of infinite radius and mass with its own E, nu and friction,
so ``R* = R_i`` and ``m* = m_i``; the law is :func:`hertz.hertz_mindlin_law`.
Each wall is the half-space behind the plane through ``point`` with unit
``normal`` pointing towards the particles: a sphere whose centre lies at signed
distance ``s`` from the plane overlaps it by ``R_i - s`` (a centre behind the
plane is still pushed out).  Walls do not rotate; the contact point moves with
the wall velocity and lies a lever ``R_i - delta/2`` from the centre, as for
pairs.  Every (sphere, wall) combination is evaluated densely: W is small.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from bpmjax.contacts.hertz import ContactParams, effective_moduli, hertz_mindlin_law


class WallParams(NamedTuple):
    """W planar walls.

    point (W, 3) m, a point of each plane at the reference time.  normal (W, 3)
    unit, pointing from the wall into the particle side.  velocity (W, 3) m/s.
    youngs_modulus (W,) Pa (``inf`` for a rigid wall), poisson (W,),
    friction (W,) sphere-wall Coulomb coefficient.
    """

    point: jax.Array
    normal: jax.Array
    velocity: jax.Array
    youngs_modulus: jax.Array
    poisson: jax.Array
    friction: jax.Array


def _per_particle(value, dtype):
    """A scalar or per-particle (N,) parameter shaped to broadcast against (N, W)."""
    value = jnp.asarray(value).astype(dtype)
    return value if value.ndim == 0 else value[:, None]


def wall_forces(wall_point_now, wall_params: WallParams, x, v, w, radii, mass, history, dt,
                params: ContactParams):
    """Sphere-wall loads for every sphere against every wall.

    wall_point_now (W, 3) m, the planes' current points.  x (N, 3) m, v (N, 3)
    m/s, w (N, 3) rad/s, radii (N,) m, mass (N,) kg, history (N, W, 3) m
    (tangential spring per sphere-wall pair), dt s.  params: the particles'
    :class:`ContactParams`; its E and nu are the sphere side of E* and G*, its
    restitution is the sphere-wall restitution (the wall's friction is used).

    Returns ``force`` (N, 3) N and ``torque`` (N, 3) N m on the spheres,
    ``reaction`` (W, 3) N, the force on each wall, ``new_history`` (N, W, 3) m and
    ``energy`` () J stored in the wall contacts.
    """
    with jax.named_scope("wall_contacts"):
        dtype = x.dtype
        wall_normal = wall_params.normal.astype(dtype)
        plane_offset = jnp.sum(wall_point_now.astype(dtype) * wall_normal, axis=-1)
        signed_distance = x @ wall_normal.T - plane_offset[None, :]  # (N, W)
        overlap = radii[:, None] - signed_distance
        lever = radii[:, None] - 0.5 * overlap
        normal = jnp.broadcast_to(-wall_normal[None, :, :], history.shape)  # sphere -> wall
        contact_velocity = (wall_params.velocity.astype(dtype)[None, :, :] - v[:, None, :]
                            - jnp.cross(lever[..., None] * w[:, None, :], normal))

        e_star, g_star = effective_moduli(
            _per_particle(params.youngs_modulus, dtype), _per_particle(params.poisson, dtype),
            wall_params.youngs_modulus.astype(dtype)[None, :],
            wall_params.poisson.astype(dtype)[None, :])
        load = hertz_mindlin_law(
            normal, overlap, contact_velocity, history, jnp.ones(overlap.shape, bool),
            e_star, g_star, radii[:, None], mass[:, None],
            _per_particle(params.restitution, dtype),
            wall_params.friction.astype(dtype)[None, :], dt)

        force = -jnp.sum(load.force, axis=1)
        torque = -jnp.sum(jnp.cross(lever[..., None] * normal, load.tangential), axis=1)
        reaction = jnp.sum(load.force, axis=0)
        return force, torque, reaction, load.history, jnp.sum(load.energy)
