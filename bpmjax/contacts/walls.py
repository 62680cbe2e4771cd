"""Planar walls: Hertz-Mindlin contacts between spheres and half-spaces.

A wall is a sphere of infinite radius and mass with its own E, nu and friction,
so ``R* = R_i`` and ``m* = m_i``; the law is :func:`hertz.hertz_mindlin_law`.
Each wall is the half-space behind the plane through ``point`` with unit
``normal`` pointing towards the particles: a sphere whose centre lies at signed
distance ``s`` from the plane overlaps it by ``R_i - s`` (a centre behind the
plane is still pushed out).  Walls do not rotate; the contact point moves with
the wall velocity and lies a lever ``R_i - delta/2`` from the centre, as for
pairs.  :func:`wall_forces` evaluates every (sphere, wall) combination densely;
:func:`wall_forces_compact` (what the contact stage uses with a neighbour list) tests
every combination for overlap (one dot product) and runs the law on the touching
spheres only, with the same arithmetic and the same result.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from bpmjax.contacts.hertz import ContactParams, effective_moduli, hertz_mindlin_law
from bpmjax.contacts.neighbours import compact_indices
from bpmjax.core.safemath import dot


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
                params: ContactParams, dissipation: bool = False):
    """Sphere-wall loads for every sphere against every wall.

    wall_point_now (W, 3) m, the planes' current points.  x (N, 3) m, v (N, 3)
    m/s, w (N, 3) rad/s, radii (N,) m, mass (N,) kg, history (N, W, 3) m
    (tangential spring per sphere-wall pair), dt s.  params: the particles'
    :class:`ContactParams`; its E and nu are the sphere side of E* and G*, its
    restitution is the sphere-wall restitution (the wall's friction is used).

    Returns ``force`` (N, 3) N and ``torque`` (N, 3) N m on the spheres,
    ``reaction`` (W, 3) N, the force on each wall, ``new_history`` (N, W, 3) m and
    ``energy`` () J stored in the wall contacts.  With ``dissipation`` (static) also the
    viscous parts ``damping_force`` (N, 3) N and ``damping_torque`` (N, 3) N m on the spheres
    and ``damping_reaction`` (W, 3) N on the walls, ``slip`` () J, the energy the Coulomb
    cap removed this step, and ``unworked`` () J, the spring energy lost without work
    (``hertz.hertz_mindlin_law``).
    """
    with jax.named_scope("wall_contacts"):
        dtype = x.dtype
        wall_normal = wall_params.normal.astype(dtype)
        plane_offset = dot(wall_point_now.astype(dtype), wall_normal)
        signed_distance = dot(x[:, None, :], wall_normal[None, :, :]) - plane_offset[None, :]  # (N, W)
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
        if dissipation:
            return (force, torque, reaction, load.history, jnp.sum(load.energy), -jnp.sum(load.damping, axis=1),
                    -jnp.sum(jnp.cross(lever[..., None] * normal, load.damping_tangential), axis=1),
                    jnp.sum(load.damping, axis=0), jnp.sum(load.slip), jnp.sum(load.unworked))
        return force, torque, reaction, load.history, jnp.sum(load.energy)


def touching_lists(touch, capacity: int):
    """Compact per-wall lists of the spheres that touch, in particle order.

    touch (N, W) bool.  Returns ``index`` (W, capacity) int32, padded with N, and
    ``count`` (W,) int32, the touching spheres of each wall (the list holds the first
    ``capacity``: ``count > capacity`` is an overflow).
    """
    index = jax.vmap(compact_indices, in_axes=(0, None))(touch.T, capacity)
    return index, jnp.sum(touch, axis=0, dtype=jnp.int32)


def wall_forces_compact(wall_point_now, wall_params: WallParams, x, v, w, radii, mass, history, dt,
                        params: ContactParams, capacity: int, share=None, dissipation: bool = False):
    """:func:`wall_forces`, with the law evaluated only on the spheres that touch a wall.

    The signed distances (N, W) are computed for every sphere (cheap); the spheres that
    overlap a wall are compacted into per-wall lists of ``capacity`` slots
    (:func:`touching_lists`) and the Hertz-Mindlin law runs on those alone, under
    ``lax.cond``: not at all when nothing touches.  Every other sphere-wall pair gives
    zero load and zero history, exactly as in :func:`wall_forces` (the touch test is the
    same arithmetic on the same overlap).  ``share``: a function that turns the "anything
    touches" flag into the decision taken (e.g. or'ed over a vmap axis); None: as is.

    Returns ``(force, torque, reaction, new_history, energy, count)``, the first five as
    :func:`wall_forces`, and ``count`` (W,) int32, the spheres touching each wall
    (``count > capacity``: overflow, the loads are incomplete).  With ``dissipation`` the five
    dissipation outputs of :func:`wall_forces` come between ``energy`` and ``count``.
    """
    with jax.named_scope("wall_contacts"):
        n, n_walls = x.shape[0], history.shape[1]
        dtype = x.dtype
        wall_normal = wall_params.normal.astype(dtype)
        plane_offset = dot(wall_point_now.astype(dtype), wall_normal)
        signed_distance = dot(x[:, None, :], wall_normal[None, :, :]) - plane_offset[None, :]  # (N, W)
        overlap = radii[:, None] - signed_distance
        touch = overlap > 0
        decide = jnp.any(touch)
        if share is not None:
            decide = share(decide)

        def evaluate(history):
            index, _ = touching_lists(touch, capacity)  # (W, K)
            valid = index < n
            pc = jnp.minimum(index, n - 1)
            ov = jnp.take_along_axis(overlap.T, pc, axis=1)
            lever = radii[pc] - 0.5 * ov
            normal = jnp.broadcast_to(-wall_normal[:, None, :], pc.shape + (3,))  # sphere -> wall
            contact_velocity = (wall_params.velocity.astype(dtype)[:, None, :] - v[pc]
                                - jnp.cross(lever[..., None] * w[pc], normal))

            def at(value):
                value = jnp.asarray(value).astype(dtype)
                return value if value.ndim == 0 else value[pc]

            e_star, g_star = effective_moduli(
                at(params.youngs_modulus), at(params.poisson),
                wall_params.youngs_modulus.astype(dtype)[:, None],
                wall_params.poisson.astype(dtype)[:, None])
            rows = jnp.broadcast_to(jnp.arange(n_walls, dtype=jnp.int32)[:, None], pc.shape)
            old = history[pc, rows]  # (W, K, 3)
            load = hertz_mindlin_law(
                normal, ov, contact_velocity, old, valid,
                e_star, g_star, radii[pc], mass[pc], at(params.restitution),
                wall_params.friction.astype(dtype)[:, None], dt)
            torque_rows = -jnp.cross(lever[..., None] * normal, load.tangential)
            parts = [-load.force, torque_rows]
            if dissipation:
                parts += [-load.damping, -jnp.cross(lever[..., None] * normal, load.damping_tangential)]
            both = jnp.concatenate(parts, axis=-1).reshape(-1, 6 * (len(parts) // 2))
            loads = jax.ops.segment_sum(both, index.reshape(-1), num_segments=n + 1)[:n]
            new_history = (jnp.zeros((n + 1, n_walls, 3), dtype)
                           .at[index, rows].set(load.history, mode="drop")[:n])
            out = (loads[:, :3], loads[:, 3:6], jnp.sum(load.force, axis=1), new_history,
                   jnp.sum(load.energy))
            if dissipation:
                out += (loads[:, 6:9], loads[:, 9:], jnp.sum(load.damping, axis=1), jnp.sum(load.slip),
                        jnp.sum(load.unworked))
            return out

        def skip(history):
            zeros = jnp.zeros((n, 3), dtype)
            out = zeros, zeros, jnp.zeros((n_walls, 3), dtype), jnp.zeros_like(history), jnp.zeros((), dtype)
            if dissipation:
                out += (zeros, zeros, jnp.zeros((n_walls, 3), dtype), jnp.zeros((), dtype), jnp.zeros((), dtype))
            return out

        out = jax.lax.cond(decide, evaluate, skip, history)
        return out + (jnp.sum(touch, axis=0, dtype=jnp.int32),)
