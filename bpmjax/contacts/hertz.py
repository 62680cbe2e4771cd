"""Simplified Hertz-Mindlin contacts over a fixed-capacity pair list.

The contact law is the "Hertz-Mindlin (no slip)" model of EDEM and LIGGGHTS
(``model hertz``, ``tangential history``), after Tsuji, Tanaka & Ishida, Powder
Technol. 71 (1992) 239 for the damping and Mindlin (1949) for the tangential
stiffness; see docs/physics.md, "Contacts".  For a contact of effective modulus E*,
shear modulus G*, radius R*, mass m* and overlap delta:

- normal, on j along n (n from i to j):
  ``F_n = 4/3 E* sqrt(R*) delta^1.5 - gamma_n v_n``, ``S_n = 2 E* sqrt(R* delta)``,
  ``gamma_n = -2 sqrt(5/6) b sqrt(S_n m*)``, ``b = ln(e)/sqrt(ln(e)^2 + pi^2)``.
  ``v_n`` is the separation rate; the force is not clipped at zero, which keeps
  the restitution of a head-on impact exactly ``e`` for any speed.
- tangential: ``xi`` (the spring history of the slot) is projected on the
  current tangent plane, then ``xi += v_t dt``; ``S_t = 8 G* sqrt(R* delta)``,
  ``F_t = -S_t xi - gamma_t v_t`` (``gamma_t`` as ``gamma_n`` with ``S_t``).  When
  ``|F_t| > mu |F_n|`` the force is scaled onto the cone and the spring is reset
  so that it alone carries it, ``xi = -F_t/S_t`` (no damping while sliding, as in
  LIGGGHTS).  ``xi`` is zeroed when the contact opens.
- torques: the force acts at the middle of the overlap, a lever ``l = R - delta/2``
  from each centre (the LAMMPS granular convention).  docs/physics.md writes ``R_i``;
  the middle of the overlap is used instead because the two levers then add up to
  the centre distance, so pair loads conserve angular momentum exactly.
- elastic energy: ``8/15 E* sqrt(R*) delta^2.5 + 1/2 S_t |xi|^2``.
- dissipation (what the energy balance of a blast books, ``dissipation=True``): the damping part
  of the force, ``-gamma_n v_n n - gamma_t v_t`` (the tangential part only while sticking), whose
  power the engine takes at the step's full-step velocities, and the work of the Coulomb cap,
  ``S_t (xi_trial - xi) . (xi_p + xi) / 2`` (``xi_trial`` the spring before the cap, ``xi`` after
  it, ``xi_p`` the previous step's spring projected on this tangent plane): the slip against the
  spring's mean force over the step (velocity Verlet drives the step's motion half by the load
  before it and half by the load after it).  Apart from these, the spring's energy changes without work:
  ``S_t`` follows the overlap, the projection on the new tangent plane shortens ``xi`` and the
  spring is cut when the contact opens (the law's own non-conservation).  ``unworked`` is that
  loss, ``1/2 S_t' |xi'|^2 - 1/2 S_t |xi_p|^2`` (primes: the previous step, its overlap taken as
  ``delta + v_n dt``; ``xi_p`` the projected spring), of either sign.

Pair keys: pairs are matched as lexicographically sorted (i, j) rows with a
binary search (:func:`sort_pairs`), not as scalar keys ``i*(N+1)+j``, because
the scalar key overflows int32 above N = 46340 particles and int64 exists in
JAX only with x64 enabled.

SI units throughout: m, s, kg, N, Pa, J.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from bpmjax.core.safemath import safe_divide, safe_norm, safe_sqrt

_SQRT_5_6 = math.sqrt(5.0 / 6.0)


class ContactParams(NamedTuple):
    """Particle material for contacts; each field a scalar or per particle (N,).

    youngs_modulus: Pa.  poisson: -.  restitution: normal coefficient e in (0, 1].
    friction: Coulomb coefficient mu.  For a pair, E and nu combine through E*
    and G*; restitution and friction of the two particles are averaged.
    """

    youngs_modulus: jax.Array
    poisson: jax.Array
    restitution: jax.Array
    friction: jax.Array


class ContactLoad(NamedTuple):
    """Output of :func:`hertz_mindlin_law`, per contact (leading dims ``...``).

    force: (..., 3) N, total force on body j.  tangential: (..., 3) N, its
    tangential part.  history: (..., 3) m, updated spring.  energy: (...,) J.
    damping: (..., 3) N, the viscous part of ``force`` (normal, and tangential
    while sticking).  damping_tangential: (..., 3) N, its tangential part.
    slip: (...,) J, the energy the Coulomb cap took out of the spring this step.
    unworked: (...,) J, the spring energy lost this step without work (stiffness
    change, projection, opening); negative where it was gained.
    """

    force: jax.Array
    tangential: jax.Array
    history: jax.Array
    energy: jax.Array
    damping: jax.Array = None
    damping_tangential: jax.Array = None
    slip: jax.Array = None
    unworked: jax.Array = None


def effective_moduli(e_i, nu_i, e_j, nu_j):
    """(E*, G*) in Pa of two materials (docs/physics.md); broadcasts.

    A rigid body is ``E = inf``.
    """
    e_star = 1.0 / ((1.0 - nu_i**2) / e_i + (1.0 - nu_j**2) / e_j)
    g_star = 1.0 / (2.0 * (2.0 - nu_i) * (1.0 + nu_i) / e_i
                    + 2.0 * (2.0 - nu_j) * (1.0 + nu_j) / e_j)
    return e_star, g_star


def damping_ratio(restitution):
    """``b = ln(e)/sqrt(ln(e)^2 + pi^2)``, in (-1, 0]; e is clipped to (0, 1]."""
    e = jnp.asarray(restitution)
    log_e = jnp.log(jnp.clip(e, jnp.finfo(e.dtype).tiny, 1.0))
    return log_e / jnp.sqrt(log_e**2 + jnp.pi**2)


def hertz_mindlin_law(normal, overlap, contact_velocity, history, active,
                      e_star, g_star, r_star, m_star, restitution, friction, dt) -> ContactLoad:
    """The contact law of one contact, vectorised over leading dims ``...``.

    normal (..., 3) unit vector from body i to body j.  overlap (...,) m.
    contact_velocity (..., 3) m/s, velocity of j relative to i at the contact
    point.  history (..., 3) m, tangential spring from the previous step.
    active (...,) bool.  e_star, g_star (...,) Pa; r_star (...,) m; m_star (...,)
    kg; restitution, friction (...,); dt s.  Contacts that are inactive or not
    overlapping give zero load, zero energy and zero history.
    """
    touch = active & (overlap > 0)
    delta = jnp.where(touch, overlap, 0.0)
    sqrt_rd = safe_sqrt(r_star * delta)
    s_n = 2.0 * e_star * sqrt_rd
    s_t = 8.0 * g_star * sqrt_rd
    b = damping_ratio(restitution)
    gamma_n = -2.0 * _SQRT_5_6 * b * safe_sqrt(s_n * m_star)
    gamma_t = -2.0 * _SQRT_5_6 * b * safe_sqrt(s_t * m_star)

    # the reductions stay jnp.sum, not safemath.dot: written out, the 1-ulp change of v_n moved the UCS of
    # tests/test_ucs.py's float32 run by 0.05 % and of its sweep member by 0.4 % (a test of two roads at 0.3 %):
    # the peak's beam-break avalanche is that sensitive to round-off here; kept as it was measured
    v_n = jnp.sum(contact_velocity * normal, axis=-1)
    v_t = contact_velocity - v_n[..., None] * normal
    f_n = (4.0 / 3.0) * e_star * sqrt_rd * delta - gamma_n * v_n

    xi = history - jnp.sum(history * normal, axis=-1, keepdims=True) * normal
    xi_p = jnp.where(touch[..., None], xi, 0.0)
    xi = xi + v_t * dt
    f_t = -s_t[..., None] * xi - gamma_t[..., None] * v_t
    limit = friction * jnp.abs(f_n)
    f_t_norm = safe_norm(f_t)
    slip = f_t_norm > limit
    f_t = jnp.where(slip[..., None], f_t * safe_divide(limit, f_t_norm)[..., None], f_t)
    xi_trial = xi
    xi = jnp.where(slip[..., None], -safe_divide(f_t, s_t[..., None]), xi)

    f_n = jnp.where(touch, f_n, 0.0)
    f_t = jnp.where(touch[..., None], f_t, 0.0)
    xi = jnp.where(touch[..., None], xi, 0.0)
    energy = jnp.where(touch, (8.0 / 15.0) * e_star * sqrt_rd * delta**2
                       + 0.5 * s_t * jnp.sum(xi * xi, axis=-1), 0.0)
    # the dissipative parts (unused outputs cost nothing under jit): the viscous force, and the energy
    # the cap removed from the spring (the spring alone carries the capped force: no damping then)
    damp_t = jnp.where((touch & ~slip)[..., None], -gamma_t[..., None] * v_t, 0.0)
    damp = jnp.where(touch[..., None], (-gamma_n * v_n)[..., None] * normal, 0.0) + damp_t
    # the cap's work: the spring's slip xi_trial - xi against its mean force over the step,
    # S_t (xi_p + xi) / 2 (the load at each end of the step drives half the step's motion)
    slip_energy = jnp.where(touch & slip, 0.5 * s_t * jnp.sum((xi_trial - xi) * (xi + xi_p), axis=-1), 0.0)
    # the spring's energy at the end of the previous step (its overlap from this one and the separation
    # rate) less the projected spring's at this overlap: lost without work
    delta_old = jnp.where(active, jnp.maximum(overlap + v_n * dt, 0.0), 0.0)
    s_t_old = 8.0 * g_star * safe_sqrt(r_star * delta_old)
    unworked = 0.5 * (s_t_old * jnp.sum(history * history, axis=-1) - s_t * jnp.sum(xi_p * xi_p, axis=-1))
    # and the work the spring's force did on this step's motion v_t dt = xi_trial - xi_p over its change
    # of stiffness: half of the motion is driven by the load before it, -S_t' xi_p, not -S_t xi_p
    unworked = unworked + 0.5 * (s_t_old - s_t) * jnp.sum((xi_trial - xi_p) * xi_p, axis=-1)
    unworked = jnp.where(active, unworked, 0.0)
    return ContactLoad(force=f_n[..., None] * normal + f_t, tangential=f_t,
                       history=xi, energy=energy, damping=damp, damping_tangential=damp_t, slip=slip_energy,
                       unworked=unworked)


def _per_pair(value, i, j, dtype):
    """Values of a scalar or per-particle (N,) parameter at both ends of each pair."""
    value = jnp.asarray(value).astype(dtype)
    if value.ndim == 0:
        return value, value
    return value[i], value[j]


def pair_normal_energy(params: ContactParams, radii, i, j, distance, mask):
    """(P,) J: the Hertz normal energy 8/15 E* sqrt(R*) delta^2.5 of the sphere pairs (i, j) at centre
    ``distance`` (m), zero where ``mask`` is false or the spheres do not overlap (the law's own energy,
    for a pair that becomes a contact already overlapping)."""
    dtype = radii.dtype
    e_i, e_j = _per_pair(params.youngs_modulus, i, j, dtype)
    nu_i, nu_j = _per_pair(params.poisson, i, j, dtype)
    e_star, _ = effective_moduli(e_i, nu_i, e_j, nu_j)
    r_star = radii[i] * radii[j] / (radii[i] + radii[j])
    delta = jnp.where(mask, jnp.maximum(radii[i] + radii[j] - distance, 0.0), 0.0)
    return (8.0 / 15.0) * e_star * jnp.sqrt(r_star) * delta**2.5


def contact_forces(pairs, pair_active, x, v, w, radii, mass, history,
                   params: ContactParams, dt, dissipation: bool = False):
    """Particle-particle Hertz-Mindlin loads over a pair list.

    pairs (C, 2) int32, padded with N.  pair_active (C,) bool: slots to evaluate
    (false for padding and for pairs joined by an intact beam).  x (N, 3) m,
    v (N, 3) m/s, w (N, 3) rad/s (lab frame), radii (N,) m, mass (N,) kg,
    history (C, 3) m (tangential spring per slot), params :class:`ContactParams`,
    dt s.

    Returns ``force`` (N, 3) N, ``torque`` (N, 3) N m, ``new_history`` (C, 3) m
    and ``energy`` () J, the elastic energy stored in the contacts.  With
    ``dissipation`` (static) also ``damping_force`` (N, 3) N and ``damping_torque``
    (N, 3) N m, the viscous parts of force and torque (their power is the damping's
    dissipation rate), ``slip`` () J, the energy the Coulomb cap removed this step, and
    ``unworked`` () J, the spring energy lost without work (``hertz_mindlin_law``).
    """
    with jax.named_scope("hertz_contacts"):
        n = x.shape[0]
        dtype = x.dtype
        i, j = pairs[:, 0], pairs[:, 1]
        ic, jc = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
        active = pair_active & (i < n) & (j < n)

        d = x[jc] - x[ic]
        dist = safe_norm(d)
        normal = safe_divide(d, dist[:, None])
        r_i, r_j = radii[ic], radii[jc]
        overlap = r_i + r_j - dist
        lever_i = r_i - 0.5 * overlap
        lever_j = r_j - 0.5 * overlap
        spin = lever_i[:, None] * w[ic] + lever_j[:, None] * w[jc]
        contact_velocity = v[jc] - v[ic] - jnp.cross(spin, normal)

        e_i, e_j = _per_pair(params.youngs_modulus, ic, jc, dtype)
        nu_i, nu_j = _per_pair(params.poisson, ic, jc, dtype)
        rest_i, rest_j = _per_pair(params.restitution, ic, jc, dtype)
        mu_i, mu_j = _per_pair(params.friction, ic, jc, dtype)
        e_star, g_star = effective_moduli(e_i, nu_i, e_j, nu_j)
        m_i, m_j = mass[ic], mass[jc]
        load = hertz_mindlin_law(
            normal, overlap, contact_velocity, history, active,
            e_star, g_star, r_i * r_j / (r_i + r_j), m_i * m_j / (m_i + m_j),
            0.5 * (rest_i + rest_j), 0.5 * (mu_i + mu_j), dt)

        # force -F on i and +F on j, torque -l n x F_t on both, in one scatter of
        # (2C, 6) rows [force, torque]; row N collects the padding and is dropped
        torque_i = -jnp.cross(lever_i[:, None] * normal, load.tangential)
        torque_j = -jnp.cross(lever_j[:, None] * normal, load.tangential)
        row_i = [-load.force, torque_i]
        row_j = [load.force, torque_j]
        if dissipation:  # the viscous parts too, in the same scatter
            row_i += [-load.damping, -jnp.cross(lever_i[:, None] * normal, load.damping_tangential)]
            row_j += [load.damping, -jnp.cross(lever_j[:, None] * normal, load.damping_tangential)]
        rows = jnp.concatenate([jnp.concatenate(row_i, axis=-1), jnp.concatenate(row_j, axis=-1)])
        loads = jax.ops.segment_sum(rows, jnp.concatenate([i, j]), num_segments=n + 1)[:n]
        if dissipation:
            return (loads[:, :3], loads[:, 3:6], load.history, jnp.sum(load.energy),
                    loads[:, 6:9], loads[:, 9:], jnp.sum(load.slip), jnp.sum(load.unworked))
        return loads[:, :3], loads[:, 3:], load.history, jnp.sum(load.energy)


def sort_pairs(pairs):
    """Lexicographic order of (i, j) rows.

    pairs (P, 2) int.  Returns ``(sorted_pairs (P, 2) int32, order (P,) int32)``
    with ``sorted_pairs = pairs[order]``; this is the key format that
    :func:`bonded_mask` expects for the beams (``beam_keys_sorted, beam_sorted_index``).
    """
    pairs = jnp.asarray(pairs).astype(jnp.int32)
    index = jnp.arange(pairs.shape[0], dtype=jnp.int32)
    first, second, order = jax.lax.sort((pairs[:, 0], pairs[:, 1], index), num_keys=2)
    return jnp.stack([first, second], axis=-1), order


def _lex_searchsorted(sorted_pairs, query):
    """(Q,) int32: first k with ``sorted_pairs[k] >= query`` (lexicographic), or K."""
    k = sorted_pairs.shape[0]
    q0, q1 = query[:, 0], query[:, 1]

    def halve(_, bounds):
        lo, hi = bounds
        mid = (lo + hi) // 2
        row = sorted_pairs[jnp.minimum(mid, k - 1)]
        less = (row[:, 0] < q0) | ((row[:, 0] == q0) & (row[:, 1] < q1))
        searching = lo < hi
        return (jnp.where(searching & less, mid + 1, lo),
                jnp.where(searching & ~less, mid, hi))

    lo = jnp.zeros(query.shape[0], jnp.int32)
    hi = jnp.full(query.shape[0], k, jnp.int32)
    lo, _ = jax.lax.fori_loop(0, max(k, 1).bit_length(), halve, (lo, hi))
    return lo


def find_pairs(sorted_pairs, query):
    """(position (Q,) int32 clipped to [0, K-1], found (Q,) bool) of ``query`` rows (Q, 2)
    in ``sorted_pairs`` (K, 2), lexicographically sorted (:func:`sort_pairs`)."""
    k = sorted_pairs.shape[0]
    pos = _lex_searchsorted(sorted_pairs, query)
    clipped = jnp.minimum(pos, k - 1)
    found = (pos < k) & jnp.all(sorted_pairs[clipped] == query, axis=-1)
    return clipped, found


def remap_history(old_pairs, old_history, new_pairs, n: int):
    """Carry tangential history across a pair-list rebuild.

    old_pairs (C_old, 2) int32, old_history (C_old, 3) m, new_pairs (C_new, 2)
    int32, all padded with ``n`` (the particle count).  Returns (C_new, 3): the
    old history of each pair present in both lists, zero for new pairs and padding.
    """
    if old_pairs.shape[0] == 0:
        return jnp.zeros((new_pairs.shape[0], 3), old_history.dtype)
    sorted_old, order = sort_pairs(old_pairs)
    pos, found = find_pairs(sorted_old, new_pairs)
    found = found & (new_pairs[:, 0] < n)
    return jnp.where(found[:, None], old_history[order[pos]], 0.0)


def bonded_mask(pairs, beam_keys_sorted, beam_sorted_index, beam_intact):
    """(C,) bool: which candidate pairs are joined by an intact beam.

    The contact stage no longer searches every step: ``neighbours.assign_bonds``
    records each slot's beam once per list build; this search is kept for the
    reference path (``ContactSpec(compact=False)``) and for tests.

    pairs (C, 2) int32 (i < j, padded with N).  beam_keys_sorted (B, 2) int32,
    the beams' (i, j) rows, i < j, in lexicographic order, and beam_sorted_index
    (B,) int32, the beam index of each sorted row: both from
    ``sort_pairs(beam_pairs)``.  beam_intact (B,) bool, indexed by beam.
    """
    if beam_keys_sorted.shape[0] == 0:
        return jnp.zeros(pairs.shape[0], bool)
    pos, found = find_pairs(beam_keys_sorted, pairs)
    return found & beam_intact[beam_sorted_index[pos]]


def rayleigh_time(radius, density, youngs_modulus, poisson):
    """Rayleigh-wave transit time (s) across a sphere of radius (m).

    ``T_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766)``, ``G = E/(2(1+nu))``
    (Li, Xu & Thornton, Powder Technol. 160 (2005) 219); density kg/m^3, E Pa.
    """
    shear_modulus = youngs_modulus / (2.0 * (1.0 + poisson))
    return jnp.pi * radius * jnp.sqrt(density / shear_modulus) / (0.1631 * poisson + 0.8766)


def hertz_contact_time(r_star, m_star, e_star, speed):
    """Duration (s) of an elastic Hertz impact at relative speed (m/s).

    ``t_H = 2.87 (m*^2 / (R* E*^2 v))^(1/5)`` (Johnson, Contact Mechanics, 1985,
    ch. 11; the exact constant is 2.868).
    """
    return 2.87 * (m_star**2 / (r_star * e_star**2 * speed)) ** 0.2


def hertz_time_step(radii, density, youngs_modulus, poisson, max_speed,
                    rayleigh_fraction: float = 0.2, steps_per_contact: float = 50.0):
    """Time step (s) for the contact law: ``min(f T_R, t_H / n)``.

    radii (N,) m; density kg/m^3, youngs_modulus Pa and poisson: scalars or (N,);
    max_speed m/s, the largest expected impact speed.  ``T_R`` is
    :func:`rayleigh_time` of the smallest particle (the usual DEM bound: the step
    must be a fraction ``f`` of it, 0.1-0.4 in EDEM/LIGGGHTS practice).  ``t_H``
    is :func:`hertz_contact_time` of two such spheres colliding at ``max_speed``
    (``R* = R/2``, ``m* = m/2``, ``E* = E/(2(1-nu^2))``); the step must resolve it
    with ``n`` steps.  Both scale linearly with the radius, so the smallest sphere
    (and the softest material for ``T_R``) governs.  ``max_speed = 0`` leaves the
    Rayleigh bound alone.
    """
    radii = jnp.asarray(radii)
    density, youngs_modulus, poisson = (
        jnp.broadcast_to(jnp.asarray(p), radii.shape) for p in (density, youngs_modulus, poisson))
    t_rayleigh = jnp.min(rayleigh_time(radii, density, youngs_modulus, poisson))
    mass = density * (4.0 / 3.0) * jnp.pi * radii**3
    t_hertz = jnp.min(hertz_contact_time(0.5 * radii, 0.5 * mass,
                                         0.5 * youngs_modulus / (1.0 - poisson**2),
                                         jnp.asarray(max_speed)))
    return jnp.minimum(rayleigh_fraction * t_rayleigh, t_hertz / steps_per_contact)
