"""The pure core: ``init`` and ``step``, and the scans built on them.

``step(model, params, state) -> (state, measure)`` is one velocity-Verlet step:

    half kick -> prescribed motion -> drift (x, q) -> loads (beams [, contacts, walls])
    -> external loads, gravity, damping -> half kick -> prescribed motion

Stages a scene does not declare are not traced at all (``Spec`` flags are Python
booleans), so a scene compiles only the physics it needs.
"""
from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bpmjax.core import beams, blastload, volumetric
from bpmjax.contacts import hertz
from bpmjax.contacts import stage as contact_stage
from bpmjax.core import quaternion as quat
from bpmjax.core.errors import Error
from bpmjax.core.safemath import dot, safe_norm
from bpmjax.core.model import Measure, State


# ---------------------------------------------------------------- particle constants
def particle_mass(params, topo):
    """Mass (N,) kg and moment of inertia (N,) kg m^2 of solid spheres."""
    rho = params.density[topo.particle_material]
    r = topo.radius
    mass = rho * (4.0 / 3.0) * jnp.pi * r**3
    return mass, 0.4 * mass * r**2


def _constraint_masks(spec, topo):
    g = topo.group
    return topo.group_fixed[g], topo.group_velocity_set[g], topo.group_angular_set[g]


def _prescribe(spec, params, topo, v, w):
    """Hold fixed and prescribed-velocity particles at their velocities."""
    if spec.n_groups == 0:
        return v, w
    fixed, vset, wset = _constraint_masks(spec, topo)
    g = topo.group
    v = jnp.where(vset[:, None], params.group_velocity[g], v)
    w = jnp.where(wset[:, None], params.group_angular_velocity[g], w)
    v = jnp.where(fixed[:, None], 0.0, v)
    w = jnp.where(fixed[:, None], 0.0, w)
    return v, w


# ---------------------------------------------------------------- loads
class InternalLoads(NamedTuple):
    """The interaction loads at a configuration (``internal_loads``)."""

    force: Any  # (N,3) N, beams + contacts + walls
    torque: Any  # (N,3) N m
    damage: Any  # (B,) beam damage after this evaluation (breakage applied)
    beam_energy: Any  # () J, beams + the volumetric term (Spec.volumetric)
    contact_energy: Any  # () J, 0 without contacts
    contact: Any  # contacts.ContactState (updated tangential history), None without contacts
    wall_force: Any  # (W,3) N, reaction on each wall; (0,3) without walls
    error: Any  # () int32 error bits set by the stages (Error.NEIGHBOUR_OVERFLOW), 0 without contacts
    # contact_stage.Dissipation of the contacts (Spec.blast with contacts: the energy balance books it); else None
    dissipation: Any = None


class Loads(NamedTuple):
    """Total loads at a configuration and their parts (``_total_loads``)."""

    force: Any  # (N,3) N, internal + applied + damping: what the kick uses
    torque: Any  # (N,3) N m
    internal: InternalLoads
    applied_force: Any  # (N,3) N, group loads + gravity; None when the spec has neither
    applied_torque: Any  # (N,3) N m, group torques; None when absent
    damping_force: Any  # (N,3) N, local + viscous damping (zero when off), + the blast's dashpots
    damping_torque: Any  # (N,3) N m
    pressure_force: Any = None  # (N,3) N, the borehole pressure (Spec.blast; part of applied_force)
    dashpot_force: Any = None  # (N,3) N, the boundary dashpots (Spec.blast; part of damping_force)


def internal_loads(model, params, state, position, quaternion, velocity, angular_velocity) -> InternalLoads:
    """All interaction loads at a configuration (beams, then contacts and walls when the spec has them)."""
    spec, topo = model.spec, model.topology
    dtype = position.dtype
    n = position.shape[0]
    with jax.named_scope("beams"):
        if spec.n_beams > 0:
            force, torque, damage, e_beam = beams.loads(spec, params, topo, position, quaternion, state.damage)
        else:
            force = jnp.zeros((n, 3), dtype)
            torque = jnp.zeros((n, 3), dtype)
            damage, e_beam = state.damage, jnp.zeros((), dtype)
    if spec.volumetric and spec.n_beams > 0:
        with jax.named_scope("volumetric"):
            # the same weights as the beams' loads: the damage after this evaluation's breakage
            weight = 1.0 - beams.effective_damage(spec, damage)
            f_vol, e_vol = volumetric.loads(params, topo, position, weight)
            force, e_beam = force + f_vol, e_beam + e_vol
    if spec.contacts is None:
        zero = jnp.zeros((), dtype)
        return InternalLoads(force, torque, damage, e_beam, zero, state.contact, jnp.zeros((spec.n_walls, 3), dtype), 0)
    with jax.named_scope("contacts"):
        mass, _ = particle_mass(params, topo)
        # the dissipative parts only where a balance books them (the blast): no other scene traces them
        fc, tc, cstate, e_c, reaction, err, *diss = contact_stage.loads(
            model, params, state.contact, state.wall_position, position, velocity, angular_velocity, mass, damage,
            dissipation=spec.blast is not None,
        )
        return InternalLoads(force + fc, torque + tc, damage, e_beam, e_c, cstate, reaction, err,
                             diss[0] if diss else None)


def _applied_loads(spec, params, topo, mass, position):
    """External group loads and gravity (N,3) force, (N,3) torque; None when absent."""
    force = torque = None
    if spec.external_loads:
        force = params.group_force[topo.group]
        torque = params.group_torque[topo.group]
    if spec.gravity:
        g = mass[:, None] * params.gravity[None, :]
        force = g if force is None else force + g
    return force, torque


def _damping(spec, params, force, torque, v, w, mass, inertia):
    """Cundall local damping -alpha |F| sign(v) per component, and/or viscous -c m v."""
    fd = jnp.zeros_like(force)
    td = jnp.zeros_like(torque)
    if spec.local_damping:
        a = params.damping_local
        fd = fd - a * jnp.abs(force) * jnp.sign(v)
        td = td - a * jnp.abs(torque) * jnp.sign(w)
    if spec.viscous_damping:
        c = params.damping_viscous
        fd = fd - c * mass[:, None] * v
        td = td - c * inertia[:, None] * w
    return fd, td


def _total_loads(model, params, state, x, q, v, w, mass, inertia) -> Loads:
    """Internal + applied + damping loads, and the parts the energy bookkeeping needs."""
    spec, topo = model.spec, model.topology
    inner = internal_loads(model, params, state, x, q, v, w)
    with jax.named_scope("applied"):
        f_app, t_app = _applied_loads(spec, params, topo, mass, x)
        f_press = f_dash = None
        if spec.blast is not None:
            # the loads at the new configuration belong to its time, t + dt (t = 0 at rest: dt = 0 there)
            f_press, f_support = blastload.applied(spec.blast, params.blast, x, state.time + params.dt)
            f_blast = f_press + f_support
            f_app = f_blast if f_app is None else f_app + f_blast
        force = inner.force if f_app is None else inner.force + f_app
        torque = inner.torque if t_app is None else inner.torque + t_app
    with jax.named_scope("damping"):
        f_damp, t_damp = _damping(spec, params, force, torque, v, w, mass, inertia)
        if spec.blast is not None and spec.blast.dashpots:
            f_dash = blastload.dashpot(params.blast, v)
            f_damp = f_damp + f_dash
        return Loads(force + f_damp, torque + t_damp, inner, f_app, t_app, f_damp, t_damp, f_press, f_dash)


# ---------------------------------------------------------------- init / step
def init(model, params, position, velocity=None, angular_velocity=None, quaternion=None, damage=None):
    """A state at rest (or with the given velocities), loads evaluated at t = 0.

    position (N,3) m; velocity, angular_velocity (N,3); quaternion (N,4) (identity by default).
    Compiled (the first neighbour-list build would otherwise run op by op).
    """
    # the defaults made here as arrays: every call has one argument structure, so a state built at
    # rest and one rebuilt with other parameters (a calibration candidate) share one compiled init
    dtype = model.spec.dtype
    n = np.shape(position)[0]
    zeros = np.zeros((n, 3), dtype)
    velocity = zeros if velocity is None else velocity
    angular_velocity = zeros if angular_velocity is None else angular_velocity
    if quaternion is None:
        quaternion = np.zeros((n, 4), dtype)
        quaternion[:, 0] = 1.0
    damage = np.zeros((model.spec.n_beams,), dtype) if damage is None else damage
    return _init_jit(model, params, position, velocity, angular_velocity, quaternion, damage)


def _init(model, params, position, velocity, angular_velocity, quaternion, damage):
    spec, topo = model.spec, model.topology
    dtype = spec.dtype
    position = jnp.asarray(position, dtype)
    n = position.shape[0]
    zeros = jnp.zeros((n, 3), dtype)
    v = zeros if velocity is None else jnp.asarray(velocity, dtype)
    w = zeros if angular_velocity is None else jnp.asarray(angular_velocity, dtype)
    if quaternion is None:
        quaternion = jnp.zeros((n, 4), dtype).at[:, 0].set(1.0)
    damage = jnp.zeros((spec.n_beams,), dtype) if damage is None else jnp.asarray(damage, dtype)
    v, w = _prescribe(spec, params, topo, v, w)
    zero = jnp.zeros((), dtype)
    cstate = wall_position = wall_travel = None
    if spec.contacts is not None:
        cstate = contact_stage.init_state(spec, position, topo.radius, spec.n_walls)
        if spec.n_walls:
            wall_position = jnp.asarray(params.walls.point, dtype)
            wall_travel = jnp.zeros_like(wall_position)
    state = State(
        position=position,
        quaternion=jnp.asarray(quaternion, dtype),
        velocity=v,
        angular_velocity=w,
        force=zeros,
        torque=zeros,
        damage=damage,
        time=zero,
        step=jnp.zeros((), jnp.int32),
        error=jnp.zeros((), jnp.int32),
        dissipated=zero,
        external_work=zero,
        contact=cstate,
        wall_position=wall_position,
        wall_travel=wall_travel,
        blast=None if spec.blast is None else blastload.init_state(spec.blast, params.blast, position),
    )
    mass, inertia = particle_mass(params, topo)
    # loads at t = 0 with the tangential springs as they are: dt = 0, so the contact stage
    # does not advance them by v*dt (a step that has not happened)
    at_rest = params._replace(dt=jnp.zeros_like(params.dt))
    tot = _total_loads(model, at_rest, state, position, state.quaternion, v, w, mass, inertia)
    return state._replace(force=tot.force, torque=tot.torque, damage=tot.internal.damage, contact=tot.internal.contact)


_init_jit = jax.jit(_init)


def _group_sums(spec, topo, values):
    """Sum of (N,3) values per group -> (G,3)."""
    if spec.n_groups == 0:
        return jnp.zeros((0, 3), values.dtype)
    return jax.ops.segment_sum(values, topo.group, num_segments=spec.n_groups + 1)[: spec.n_groups]


def _group_centroids(spec, topo, position):
    if spec.n_groups == 0:
        return jnp.zeros((0, 3), position.dtype)
    total = _group_sums(spec, topo, position)
    count = jax.ops.segment_sum(jnp.ones_like(position[:, 0]), topo.group, num_segments=spec.n_groups + 1)
    return total / jnp.maximum(count[: spec.n_groups], 1.0)[:, None]


def kinetic_energy(params, topo, state):
    mass, inertia = particle_mass(params, topo)
    return 0.5 * jnp.sum(mass * dot(state.velocity, state.velocity)) + 0.5 * jnp.sum(
        inertia * dot(state.angular_velocity, state.angular_velocity)
    )


@jax.jit
def energies(model, params, state):
    """Kinetic (translational + rotational) and bond strain energy of a state (J): "beam" holds the
    beams' energy plus the volumetric term's when the spec has it (as ``Measure.beam_energy``)."""
    spec, topo = model.spec, model.topology
    e_beam = jnp.zeros((), state.position.dtype)
    if spec.n_beams:
        _, _, damage, e_beam = beams.loads(spec, params, topo, state.position, state.quaternion, state.damage)
        if spec.volumetric:
            weight = 1.0 - beams.effective_damage(spec, damage)
            e_beam = e_beam + volumetric.energy(params, topo, state.position, weight)
    return {"kinetic": kinetic_energy(params, topo, state), "beam": e_beam}


def step(model, params, state):
    """One velocity-Verlet step. Returns (new_state, Measure).

    Its stages carry ``jax.named_scope`` names (``integrate``, ``beams``, ``contacts``,
    ``applied``, ``damping``, ``energy``, ``measure``), so profiles and HLO dumps show them.
    """
    spec, topo = model.spec, model.topology
    dt = params.dt
    mass, inertia = particle_mass(params, topo)
    with jax.named_scope("integrate"):
        # half kick with the loads of the current configuration
        v = state.velocity + (0.5 * dt) * state.force / mass[:, None]
        if spec.rotation:
            w = state.angular_velocity + (0.5 * dt) * state.torque / inertia[:, None]
        else:
            w = state.angular_velocity
        v, w = _prescribe(spec, params, topo, v, w)
        frozen = None
        if spec.blast is not None and spec.blast.flight:
            # frozen flyrock stays where it was frozen (bpmjax.core.blastload)
            frozen = state.blast.frozen[:, None]
            v, w = jnp.where(frozen, 0.0, v), jnp.where(frozen, 0.0, w)
        # drift
        x = state.position + dt * v
        if spec.rotation:
            q = quat.normalize(quat.multiply(quat.from_rotation_vector(w * dt), state.quaternion))
        else:
            q = state.quaternion
        if spec.n_walls:
            # the travel is accumulated apart from the reference point (see State.wall_travel)
            travel = state.wall_travel + dt * params.walls.velocity
            state = state._replace(wall_travel=travel, wall_position=(params.walls.point + travel).astype(x.dtype))
    # loads at the new configuration (damping sees the half-step velocity)
    tot = _total_loads(model, params, state, x, q, v, w, mass, inertia)
    inner = tot.internal
    force, torque = tot.force, tot.torque
    with jax.named_scope("integrate"):
        v_new = v + (0.5 * dt) * force / mass[:, None]
        w_new = w + (0.5 * dt) * torque / inertia[:, None] if spec.rotation else w
        v_new, w_new = _prescribe(spec, params, topo, v_new, w_new)
        blast_state = state.blast
        # the full-step velocities the blast's dissipation is taken at (before the new flyrock is frozen;
        # flyrock frozen before this step stands still)
        v_power = v_new if frozen is None else jnp.where(frozen, 0.0, v_new)
        w_power = w_new if frozen is None else jnp.where(frozen, 0.0, w_new)
        if frozen is not None:
            now = state.blast.frozen | blastload.outside(params.blast, x)
            new_frozen = now & ~state.blast.frozen
            e_frozen = 0.5 * jnp.sum(jnp.where(new_frozen, mass * dot(v_new, v_new), 0.0))
            if spec.rotation:
                e_frozen = e_frozen + 0.5 * jnp.sum(jnp.where(new_frozen, inertia * dot(w_new, w_new), 0.0))
            speed = jnp.sqrt(dot(v_new, v_new))
            blast_state = blast_state._replace(
                frozen=now, launch_speed=jnp.where(new_frozen, speed, blast_state.launch_speed),
                frozen_kinetic=blast_state.frozen_kinetic + e_frozen)
            v_new, w_new = jnp.where(now[:, None], 0.0, v_new), jnp.where(now[:, None], 0.0, w_new)

    with jax.named_scope("energy"):
        # energy bookkeeping (midpoint rule, v and w at the half step); contact damping is book-kept only
        # for the blast (_blast_sinks; the host's energy check only flags growth, see host/runner.py).
        # The blast takes every load's work at the full-step velocities instead: a load F evaluated at
        # step n+1 changes the kinetic energy at the half steps by exactly dt F . v_{n+1} (velocity Verlet's
        # two half kicks), so its balance closes to the scheme's O(dt^2) (tests/test_blast_energy.py); the
        # midpoint and half-step velocities are off by O(dt) in the work of a load that does not vanish.
        v_mid = 0.5 * (v + v_new)
        if spec.blast is not None:
            v_damp, w_damp, v_app = v_power, w_power, v_power
        else:
            v_damp, w_damp, v_app = v, w, v_mid
        power_damp = jnp.sum(tot.damping_force * v_damp) + (
            jnp.sum(tot.damping_torque * w_damp) if spec.rotation else 0.0)
        dissipated = state.dissipated - dt * power_damp
        # work of the constraints (reaction on held particles) and of applied loads
        p_ext = jnp.zeros((), x.dtype)
        if spec.n_groups > 0:
            fixed, vset, wset = _constraint_masks(spec, topo)
            held_v = (vset & ~fixed)[:, None]
            held_w = (wset & ~fixed)[:, None]
            # the constraint supplies whatever keeps the velocity: minus the net load
            p_ext = p_ext - jnp.sum(jnp.where(held_v, force * v_mid, 0.0))
            p_ext = p_ext - jnp.sum(jnp.where(held_w, torque * w_new, 0.0))
        if tot.applied_force is not None:
            p_ext = p_ext + jnp.sum(tot.applied_force * v_app)
        if tot.applied_torque is not None and spec.rotation:
            w_app = w_power if spec.blast is not None else 0.5 * (w + w_new)
            p_ext = p_ext + jnp.sum(tot.applied_torque * w_app)
        external_work = state.external_work + dt * p_ext
        if spec.blast is not None:
            # the parts of the blast loads, book-kept apart (they are in external_work and dissipated too)
            if tot.pressure_force is not None:
                blast_state = blast_state._replace(
                    pressure_work=blast_state.pressure_work + dt * jnp.sum(tot.pressure_force * v_app))
            if tot.dashpot_force is not None:
                blast_state = blast_state._replace(
                    absorbed=blast_state.absorbed - dt * jnp.sum(tot.dashpot_force * v_damp))
            blast_state, p_contact = _blast_sinks(model, params, state, blast_state, inner, x, q, v_power, w_power)
            # what this step's loads booked, net: the kinetic energy at step n+1 has only the first of the two
            # half kicks of its loads, so the balance at this state takes half of it back (energy_balance)
            blast_state = blast_state._replace(last_step_work=dt * (p_ext + power_damp + p_contact))

    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(v_new))
    error = state.error | jnp.where(finite, 0, int(Error.NAN)).astype(jnp.int32) | inner.error
    new = state._replace(
        position=x,
        quaternion=q,
        velocity=v_new,
        angular_velocity=w_new,
        force=force,
        torque=torque,
        damage=inner.damage,
        time=state.time + dt,
        step=state.step + 1,
        error=error,
        dissipated=dissipated,
        external_work=external_work,
        contact=inner.contact,
        blast=blast_state,
    )
    with jax.named_scope("measure"):
        broken = beams.broken_count(spec, new.damage) if spec.n_beams else jnp.zeros((), x.dtype)
        measure = Measure(
            time=new.time,
            kinetic=kinetic_energy(params, topo, new),
            beam_energy=inner.beam_energy,
            contact_energy=inner.contact_energy,
            broken=broken,
            group_force=_group_sums(spec, topo, inner.force),
            group_position=_group_centroids(spec, topo, x),
            wall_force=inner.wall_force,
            wall_position=jnp.zeros((spec.n_walls, 3), x.dtype) if new.wall_position is None else new.wall_position,
            dissipated=dissipated,
            external_work=external_work,
            error=error,
        )
    return new, measure


def _blast_sinks(model, params, state, blast_state, inner, x, q, v_power, w_power):
    """The blast's energy sinks of one step, added to ``blast_state``: contact dissipation and broken beams;
    returns (blast_state, the power of the viscous contact forces on the particles and walls).

    * contacts: the work of the viscous contact forces, -dt (F_d . v + T_d . w) over the spheres (and
      -dt F_d . v_wall over the walls), at the full-step velocities: by velocity Verlet's kicks a load F
      evaluated at step n+1 changes the kinetic energy at the half steps by exactly dt F . v_{n+1}; plus the
      energy the Coulomb cap took out of the tangential springs (``bpmjax.contacts.hertz``); apart, the
      energy the tangential springs lost without work (``contact_unworked``).
    * broken beams: (w_before - w_after) U of the beams whose damage grew in this evaluation, U the mean of
      the beam energy at the last configuration (x_n) and this one (x_{n+1}): the kinetic energy the beam
      gave in this step is the half kick of its load at x_n, about half the energy change between the two,
      so the mean is what it still held.  Evaluated (``lax.cond``) only at the steps where a beam broke;
      there too the Hertz energy a broken beam's overlapping pair starts its contact with (it appears with no
      work done: booked as gained in ``contact_unworked``).
    """
    spec, topo = model.spec, model.topology
    dt = params.dt
    dtype = x.dtype
    power = jnp.zeros((), dtype)
    if inner.dissipation is not None:
        d = inner.dissipation
        power = jnp.sum(d.damping_force * v_power)
        if spec.rotation:
            power = power + jnp.sum(d.damping_torque * w_power)
        if spec.n_walls:
            power = power + jnp.sum(d.damping_reaction * params.walls.velocity.astype(dtype))
        blast_state = blast_state._replace(contact_dissipated=blast_state.contact_dissipated - dt * power + d.slip,
                                           contact_unworked=blast_state.contact_unworked + d.unworked)
    if spec.n_beams and spec.breakage != "off":
        before, after = state.damage, inner.damage

        def released(_):
            e = 0.0
            for pos, quat_ in ((state.position, state.quaternion), (x, q)):
                e = e + beams.released_energy(spec, params, topo, pos, quat_, before, after)
                if spec.volumetric:
                    w0 = 1.0 - beams.effective_damage(spec, before)
                    w1 = 1.0 - beams.effective_damage(spec, after)
                    e = e + volumetric.energy(params, topo, pos, w0) - volumetric.energy(params, topo, pos, w1)
            return (0.5 * e).astype(dtype)

        def created(_):
            # a broken beam's pair is a contact from this step on: the Hertz energy it starts with, if its
            # spheres overlap, appears with no work done (booked as gained: negative contact_unworked)
            i, j = topo.beam_i, topo.beam_j
            opened = (before < 0.5) & (after >= 0.5)  # the contact stage's rule for a candidate
            return jnp.sum(hertz.pair_normal_energy(params.contact, topo.radius.astype(dtype), i, j,
                                                    safe_norm(x[j] - x[i]), opened))

        pair_contacts = spec.contacts is not None and spec.contacts.neighbours is not None

        def sinks(_):
            return released(None), (created(None) if pair_contacts else jnp.zeros((), dtype))

        e_broken, e_created = jax.lax.cond(jnp.any(after != before), sinks,
                                           lambda _: (jnp.zeros((), dtype), jnp.zeros((), dtype)), None)
        blast_state = blast_state._replace(beam_broken=blast_state.beam_broken + e_broken)
        if pair_contacts:
            blast_state = blast_state._replace(contact_unworked=blast_state.contact_unworked - e_created)
    return blast_state, power


# ---------------------------------------------------------------- scans
def rollout(model, params, state, n_steps: int, checkpoints: int | None = None):
    """``n_steps`` steps in one ``lax.scan``; returns (final state, Measure stacked over steps).

    With ``checkpoints = K`` the scan is split into K segments whose insides are
    recomputed in the backward pass (``jax.checkpoint``): reverse-mode memory is
    O(K + n_steps/K) states instead of O(n_steps).  ``n_steps`` must be a multiple of K.
    """

    def body(s, _):
        return step(model, params, s)

    if not checkpoints or checkpoints <= 1:
        return jax.lax.scan(body, state, None, length=n_steps)
    if n_steps % checkpoints:
        raise ValueError(
            f"n_steps ({n_steps}) must be a multiple of checkpoints ({checkpoints}); "
            f"use e.g. {math.ceil(n_steps / checkpoints) * checkpoints} steps"
        )
    seg = n_steps // checkpoints

    @jax.checkpoint
    def segment(s, _):
        return jax.lax.scan(body, s, None, length=seg)

    final, meas = jax.lax.scan(segment, state, None, length=checkpoints)
    meas = jax.tree_util.tree_map(lambda a: a.reshape((n_steps,) + a.shape[2:]), meas)
    return final, meas


@functools.partial(jax.jit, static_argnames=("n_steps",))
def advance(model, params, state, n_steps: int):
    """Jitted chunk of ``n_steps`` steps (the unit the host runner checks between)."""
    return rollout(model, params, state, n_steps)
