"""The contact stage of the step: the glue between the engine and ``bpmjax.contacts``.

Per step: advance the walls, update the neighbour list (rebuilt only when a
particle moved more than half the skin; tangential history remapped by pair on a
rebuild), drop the pairs joined by an intact beam, evaluate Hertz–Mindlin pairs
and sphere–wall contacts.  The stage is traced only when the spec has contacts
or walls, so a beams-only scene compiles no contact search at all.

Contacts only where they can load (``ContactSpec.compact``, the default):

- after each build the list records the beam of every slot
  (``neighbours.assign_bonds``, one binary search per build, not per step); a slot
  is a contact candidate iff it holds a pair and has no beam or a broken one
  (``not damage < 0.5``, the rule of the search it replaces);
- the candidates are compacted, in slot order, into a list of
  ``NeighbourSpec.candidate_slots`` and the Hertz law runs on it alone, not at all
  (``lax.cond``) when there is none.  More candidates than slots set
  ``neighbours.CANDIDATE_OVERFLOW`` in the list's overflow bits, reported as
  ``Error.NEIGHBOUR_OVERFLOW``: the host grows the capacity and reruns the chunk;
- with a neighbour list, sphere-wall contacts run on the spheres that overlap a wall
  at this step (``walls.wall_forces_compact``; ``NeighbourSpec.wall_slots`` per wall,
  ``neighbours.WALL_OVERFLOW`` likewise).  The touch test is made every step on every
  sphere (a dot product), so a moving wall needs no reach margin or rebuild rule.

Tangential history stays per slot (and per sphere-wall pair) as before: a slot that is
not evaluated keeps its history, which is zero (a pair's history is only non-zero
while it touches as a candidate, and a slot never turns from candidate to bonded).
``compact=False`` is the previous path (every slot, a binary search per step), kept
as the reference of the tests and benchmarks.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bpmjax.contacts import hertz, neighbours, walls
from bpmjax.contacts.hertz import ContactParams
from bpmjax.contacts.walls import WallParams
from bpmjax.core.errors import Error


@dataclasses.dataclass(frozen=True)
class ContactSpec:
    """Static contact settings: the neighbour-list layout (None: walls only) and time-step inputs."""

    neighbours: neighbours.NeighbourSpec | None
    max_speed: float = 1.0  # m/s, fastest expected impact (time-step estimate)
    steps_per_contact: float = 20.0  # steps that must resolve the fastest Hertz impact
    compact: bool = True  # evaluate contacts on candidates only (False: every slot, the reference path)


class ContactState(NamedTuple):
    neighbours: Any  # NeighbourList or None
    history: Any  # (C,3) m tangential springs of the pair slots, or None
    wall_history: Any  # (N,W,3) m, or None


def init_state(spec, position, radii, n_walls: int):
    """Contact state at the start of a run (list built at ``position``)."""
    cspec = spec.contacts
    dtype = position.dtype
    nl = hist = None
    if cspec is not None and cspec.neighbours is not None:
        nl = neighbours.build(cspec.neighbours, position, radii)
        hist = jnp.zeros((cspec.neighbours.capacity, 3), dtype)
    wall_hist = jnp.zeros((position.shape[0], n_walls, 3), dtype) if n_walls else None
    return ContactState(nl, hist, wall_hist)


def resize(spec, state: ContactState, position, radii) -> ContactState:
    """Rebuild the list for a (re)allocated spec at ``position``, keeping history by pair.

    When the pair capacity is unchanged (the growth was of the cell, candidate or wall
    capacity) and the list did not overflow, the list is exact as it is and is kept,
    so the rerun chunk is the same arithmetic as a run that had the room from the start.
    """
    nspec = spec.contacts.neighbours
    old = state.neighbours

    def rebuild(_):
        new = neighbours.build(nspec, position, radii)
        hist = hertz.remap_history(old.pairs, state.history, new.pairs, spec.n_particles)
        return new, hist

    if old.pairs.shape[0] != nspec.capacity:
        new, hist = rebuild(None)
    else:
        new, hist = jax.lax.cond(old.overflow == 0, lambda _: (old, state.history), rebuild, None)
    return state._replace(neighbours=new, history=hist)


class Dissipation(NamedTuple):
    """The dissipative parts of the contact loads of one evaluation (``loads(..., dissipation=True)``)."""

    damping_force: Any  # (N,3) N, viscous part of the contact forces on the spheres
    damping_torque: Any  # (N,3) N m
    damping_reaction: Any  # (W,3) N, viscous part of the force on each wall
    slip: Any  # () J, energy the Coulomb cap took out of the tangential springs
    unworked: Any  # () J, tangential spring energy lost without work (hertz.hertz_mindlin_law), either sign


def loads(model, params, cstate: ContactState, wall_position, x, v, w, mass, damage, dissipation: bool = False):
    """(force (N,3), torque (N,3), contact state, energy (), wall reaction (W,3), error bits ()), and with
    ``dissipation`` (static) a :class:`Dissipation` after them."""
    spec, topo = model.spec, model.topology
    n = spec.n_particles
    dtype = x.dtype
    force = jnp.zeros((n, 3), dtype)
    torque = jnp.zeros((n, 3), dtype)
    energy = jnp.zeros((), dtype)
    error = jnp.zeros((), jnp.int32)
    reaction = jnp.zeros((spec.n_walls, 3), dtype)
    diss = Dissipation(force, torque, reaction, energy, energy)
    cspec = spec.contacts
    kw = dict(dissipation=True) if dissipation else {}

    def add(d, parts):
        return d._replace(damping_force=d.damping_force + parts[0], damping_torque=d.damping_torque + parts[1],
                          slip=d.slip + parts[-2], unworked=d.unworked + parts[-1])
    nl = None
    if cspec is not None and cspec.neighbours is not None:
        nspec = cspec.neighbours
        old = cstate.neighbours
        nl = neighbours.update(nspec, old, x, topo.radius)
        history = jax.lax.cond(
            neighbours.shared_decision(nspec, nl.rebuilds != old.rebuilds),
            lambda h: hertz.remap_history(old.pairs, h, nl.pairs, n),
            lambda h: h,
            cstate.history,
        )
        valid = nl.pairs[:, 0] < n
        if not cspec.compact:  # the reference path: every slot, a binary search per step
            if spec.n_beams:
                intact = damage < 0.5
                bonded = hertz.bonded_mask(nl.pairs, topo.beam_sorted_pairs, topo.beam_sorted_index, intact)
                active = valid & ~bonded
            else:
                active = valid
            f, t, history, e, *extra = hertz.contact_forces(nl.pairs, active, x, v, w, topo.radius, mass, history,
                                                            params.contact, params.dt, **kw)
        elif spec.n_beams:
            nl = jax.lax.cond(
                neighbours.shared_decision(nspec, nl.stale),
                lambda lst: neighbours.assign_bonds(lst, topo.beam_sorted_pairs, topo.beam_sorted_index),
                lambda lst: lst,
                nl,
            )
            f, t, history, e, nl, *extra = _candidate_contacts(nspec, nl, valid, x, v, w, topo.radius, mass,
                                                               history, params, damage, dissipation)
        else:  # no beams: every pair in the list is a candidate, no compaction to make
            nl = nl._replace(stale=jnp.zeros((), bool))
            zeros = jnp.zeros((n, 3), dtype)
            f, t, history, e, *extra = jax.lax.cond(
                neighbours.shared_decision(nspec, nl.n_pairs > 0),
                lambda h: hertz.contact_forces(nl.pairs, valid, x, v, w, topo.radius, mass, h, params.contact,
                                               params.dt, **kw),
                lambda h: (zeros, zeros, h, jnp.zeros((), dtype)) + ((zeros, zeros, jnp.zeros((), dtype),
                                                                      jnp.zeros((), dtype)) if dissipation else ()),
                history,
            )
        force, torque, energy = force + f, torque + t, energy + e
        if dissipation:
            diss = add(diss, extra)
        cstate = cstate._replace(history=history)
    if spec.n_walls:
        if nl is not None and cspec.compact:
            nspec = cspec.neighbours
            f, t, reaction, wh, e, *extra, count = walls.wall_forces_compact(
                wall_position, params.walls, x, v, w, topo.radius, mass, cstate.wall_history, params.dt,
                params.contact, nspec.wall_slots, share=lambda flag: neighbours.shared_decision(nspec, flag), **kw)
            most = jnp.max(count)
            nl = nl._replace(
                overflow=nl.overflow | jnp.where(most > nspec.wall_slots, neighbours.WALL_OVERFLOW, 0).astype(jnp.int32),
                n_wall_contacts=jnp.maximum(nl.n_wall_contacts, most))
        else:
            f, t, reaction, wh, e, *extra = walls.wall_forces(
                wall_position, params.walls, x, v, w, topo.radius, mass, cstate.wall_history, params.dt, params.contact,
                **kw)
        force, torque, energy = force + f, torque + t, energy + e
        if dissipation:
            diss = add(diss, extra)._replace(damping_reaction=extra[2])
        cstate = cstate._replace(wall_history=wh)
    if nl is not None:
        error = jnp.where(nl.overflow != 0, int(Error.NEIGHBOUR_OVERFLOW), 0).astype(jnp.int32)
        cstate = cstate._replace(neighbours=nl)
    if dissipation:
        return force, torque, cstate, energy, reaction, error, diss
    return force, torque, cstate, energy, reaction, error


def _candidate_contacts(nspec, nl, valid, x, v, w, radii, mass, history, params, damage, dissipation=False):
    """Hertz-Mindlin loads of the candidate slots (no intact beam), compacted; (f, t, history, e, nl), and with
    ``dissipation`` the damping force, torque, slip and unworked energies after them."""
    with jax.named_scope("contact_candidates"):
        n = x.shape[0]
        dtype = x.dtype
        capacity = nl.pairs.shape[0]
        k = nspec.candidate_slots
        bond = nl.bond
        intact = (bond >= 0) & (damage[jnp.maximum(bond, 0)] < 0.5)
        candidate = valid & ~intact
        count = jnp.sum(candidate, dtype=jnp.int32)
        nl = nl._replace(
            overflow=nl.overflow | jnp.where(count > k, neighbours.CANDIDATE_OVERFLOW, 0).astype(jnp.int32),
            n_candidates=jnp.maximum(nl.n_candidates, count))

        def evaluate(h):
            index = neighbours.compact_indices(candidate, k)  # candidate slots in order, padded with C (a padding row)
            pairs = jnp.concatenate([nl.pairs, jnp.full((1, 2), n, jnp.int32)])[index]
            old = jnp.concatenate([h, jnp.zeros((1, 3), h.dtype)])[index]
            f, t, new, e, *extra = hertz.contact_forces(pairs, index < capacity, x, v, w, radii, mass, old,
                                                        params.contact, params.dt, dissipation=dissipation)
            return (f, t, h.at[index].set(new, mode="drop"), e, *extra)

        def skip(h):
            zeros = jnp.zeros((n, 3), dtype)
            zero = jnp.zeros((), dtype)
            return (zeros, zeros, h, zero) + ((zeros, zeros, zero, zero) if dissipation else ())

        f, t, history, e, *extra = jax.lax.cond(neighbours.shared_decision(nspec, count > 0), evaluate, skip, history)
        return (f, t, history, e, nl, *extra)


def critical_time_step(model, params, state):
    """Contact time-step limit (s), or None when the spec has no contacts.

    The smaller of (a) the stability limit 2/omega of the stiffest contact spring,
    S_n = 2 E* sqrt(R* delta_max), at the Hertz maximum overlap delta_max of an
    impact at ``max_speed``, and (b) the Hertz contact time of that impact divided
    by ``steps_per_contact`` (so the fastest collision is resolved).  Evaluated for
    the smallest sphere against its twin and against the stiffest wall, at the smallest density (a lighter
    sphere has the higher contact frequency, omega ~ m^-0.4 at a given impact speed, and the shorter Hertz
    time, ~ m^0.4: the binding case where densities differ, as between a blast's layers).
    """
    spec = model.spec
    if spec.contacts is None and not spec.n_walls:
        return None
    cspec = spec.contacts
    topo = model.topology
    r = float(np.min(np.asarray(topo.radius)))
    rho = float(np.min(np.asarray(params.density)))
    m = rho * 4.0 / 3.0 * np.pi * r**3
    cp = params.contact
    E, nu = float(np.max(np.asarray(cp.youngs_modulus))), float(np.min(np.asarray(cp.poisson)))
    v = cspec.max_speed if cspec is not None else 1.0
    steps = cspec.steps_per_contact if cspec is not None else 20.0
    cases = [(0.5 * r, 0.5 * m, 1.0 / (2.0 * (1.0 - nu**2) / E))]  # sphere-sphere
    if spec.n_walls:
        wp = params.walls
        for Ew, nuw in zip(np.asarray(wp.youngs_modulus), np.asarray(wp.poisson)):
            inv = (1.0 - nu**2) / E + (0.0 if not np.isfinite(Ew) else (1.0 - nuw**2) / Ew)
            cases.append((r, m, 1.0 / inv))
    limits = []
    for r_star, m_star, e_star in cases:
        delta = (15.0 * m_star * v**2 / (16.0 * e_star * np.sqrt(r_star))) ** 0.4
        s_n = 2.0 * e_star * np.sqrt(r_star * delta)
        t_h = float(hertz.hertz_contact_time(r_star, m_star, e_star, v))
        limits += [2.0 / np.sqrt(s_n / m_star), t_h / steps]
    return float(min(limits))


def make_contact_params(spec, youngs_modulus, poisson, restitution, friction) -> ContactParams:
    dt = spec.dtype
    return ContactParams(*(jnp.asarray(v, dt) for v in (youngs_modulus, poisson, restitution, friction)))


def make_wall_params(spec, walls: list) -> WallParams:
    """Walls from dicts with point, normal, velocity (m, m/s) and youngs_modulus, poisson, friction."""
    dt = spec.dtype
    normal = np.asarray([w["normal"] for w in walls], np.float64)
    normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    return WallParams(
        point=jnp.asarray([w["point"] for w in walls], dt),
        normal=jnp.asarray(normal, dt),
        velocity=jnp.asarray([w.get("velocity", [0.0, 0.0, 0.0]) for w in walls], dt),
        youngs_modulus=jnp.asarray([w["youngs_modulus"] for w in walls], dt),
        poisson=jnp.asarray([w["poisson"] for w in walls], dt),
        friction=jnp.asarray([w["friction"] for w in walls], dt),
    )
