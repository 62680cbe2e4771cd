"""The per-step loads of a blast (``bpmjax.scenes.blast``): the borehole pressure pulse, the
non-reflecting boundary dashpots with their static support, and the freezing of flyrock.

Compiled only when ``Spec.blast`` is a :class:`BlastSpec` (every other scene traces none of it).
All quantities SI (m, s, Pa, N, kg, J).

* Pulse (Duvall-type borehole pressure, seed paper's blast case, docs/blast.md)::

      P(t) = 4 P_max (exp(-B t / sqrt 2) - exp(-sqrt 2 B t)),   t >= 0

  dP/dt = 0 where exp(B t / sqrt 2) = 2, i.e. at t* = sqrt(2) ln 2 / B, where the two exponentials
  are 1/2 and 1/4, so P(t*) = 4 P_max (1/2 - 1/4) = P_max exactly; its integral over [0, T] is
  4 P_max [sqrt 2 / B (1 - exp(-B T / sqrt 2)) - 1 / (sqrt 2 B) (1 - exp(-sqrt 2 B T))]
  (:func:`pulse_impulse`), 2 sqrt 2 P_max / B over all time.  Or a table of (t, P), linear between
  its points and 0 after the last one.
* Pressure force on particle i: ``P(t) A_i n_i``, ``A_i`` its share of the charged wall area (the
  scene computes the shares, ``bpmjax.scenes.blast.wall_shares``; 0 for every other particle),
  ``n_i`` the unit vector from the borehole axis to the particle's current centre.
* Dashpots (Lysmer & Kuhlemeyer 1969, J. Eng. Mech. Div. ASCE 95, 859): on a boundary particle of
  face-area share ``A_i`` and outward face normal ``m_i``, ``F = -A_i (rho c_p v_n m_i + rho c_s v_t)``,
  ``v_n = v . m_i``, ``v_t = v - v_n m_i``: the tractions that a plane P or S wave leaving through
  the face would carry into the infinite medium.  Given here as one symmetric matrix per particle
  (N s/m), the sum over the faces it lies on of ``rho c_p A m m^T + rho c_s A (1 - m m^T)``.  ``support`` (N,3) N: a constant force (the static
  reaction of the ground under the block, so that gravity does not make it sink into its dashpots).
* Flight domain: a particle whose centre leaves the box [low, high] is frozen where it is
  (velocity and angular velocity zero from then on); its speed at that step is kept as its
  launch speed and the kinetic energy it carried is added up (``BlastState.frozen_kinetic``).

The engine calls :func:`applied` (pressure + support: applied loads, their work is external
work), :func:`dashpot` (added to the damping forces: its work is in ``State.dissipated`` and,
apart, in ``BlastState.absorbed``) and :func:`freeze`.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from bpmjax.core.safemath import safe_normalize

PULSES = ("exponential", "table")


@dataclasses.dataclass(frozen=True)
class BlastSpec:
    """Static switches of the blast loads (part of the compile key)."""

    pulse: str | None = "exponential"  # "exponential" | "table" | None (no pressure)
    dashpots: bool = False
    flight: bool = False  # freeze particles outside the flight box

    def __post_init__(self):
        if self.pulse is not None and self.pulse not in PULSES:
            raise ValueError(f"pulse must be one of {PULSES} or None, got {self.pulse!r}")


class BlastParams(NamedTuple):
    """Traced numbers of the blast loads (N particles, K table points)."""

    p_max: Any  # () Pa
    decay: Any  # () 1/s, B
    table_time: Any  # (K,) s, increasing (pulse "table"; K >= 2)
    table_pressure: Any  # (K,) Pa
    axis_point: Any  # (3,) m, a point of the borehole axis
    axis_direction: Any  # (3,) unit vector of the axis
    wall_area: Any  # (N,) m^2, each particle's share of the charged wall (0: not exposed)
    dashpot_matrix: Any  # (N,3,3) N s/m, C_i = sum over its faces of rho c_p A m m^T + rho c_s A (1 - m m^T)
    support: Any  # (N,3) N, constant support force
    flight_low: Any  # (3,) m
    flight_high: Any  # (3,) m


class BlastState(NamedTuple):
    """What the blast loads accumulate (State.blast)."""

    pressure_work: Any  # () J, work of the borehole pressure on the particles
    absorbed: Any  # () J, energy taken out by the boundary dashpots (>= 0)
    frozen_kinetic: Any  # () J, kinetic energy the frozen flyrock carried when it was frozen
    frozen: Any  # (N,) bool, frozen flyrock
    launch_speed: Any  # (N,) m/s, speed when frozen (0 while not frozen)
    # () J, energy the contacts dissipated: the work of their viscous forces (normal, and tangential while
    # sticking) and the work of the Coulomb cap on the tangential springs' slip (bpmjax.contacts.hertz)
    contact_dissipated: Any = None
    # () J, strain energy the beams held when they broke (engine.step: the mean of its values at the last
    # intact configuration and at the one that broke them)
    beam_broken: Any = None
    # () J, contact energy lost with no work done: the tangential springs' (their stiffness follows the
    # overlap, the projection on a turned contact plane, the cut when a contact opens), less the Hertz energy a
    # broken beam's overlapping pair starts its contact with; negative where they gained it
    contact_unworked: Any = None
    # () J, the net energy the last step's non-conservative loads booked (dt F . v of the pressure, support,
    # gravity, dashpots, damping and viscous contact forces): the balance at a state takes half of it back
    last_step_work: Any = None


def pulse_exponential(t, p_max, decay):
    """P(t) = 4 P_max (exp(-B t / sqrt 2) - exp(-sqrt 2 B t)) for t >= 0, 0 before (Pa; t s, B 1/s)."""
    t = jnp.asarray(t)
    tp = jnp.maximum(t, 0.0)
    p = 4.0 * p_max * (jnp.exp(-decay * tp / math.sqrt(2.0)) - jnp.exp(-math.sqrt(2.0) * decay * tp))
    return jnp.where(t >= 0.0, p, 0.0)


def pulse_peak_time(decay: float) -> float:
    """t* = sqrt(2) ln 2 / B (s): where P(t) is largest, P(t*) = P_max."""
    return math.sqrt(2.0) * math.log(2.0) / float(decay)


def pulse_impulse(t_end: float, p_max: float, decay: float) -> float:
    """Integral of P(t) over [0, t_end] (Pa s), closed form."""
    b, s2 = float(decay), math.sqrt(2.0)
    return 4.0 * p_max * (s2 / b * (1.0 - math.exp(-b * t_end / s2)) - 1.0 / (s2 * b) * (1.0 - math.exp(-s2 * b * t_end)))


def pressure(spec: BlastSpec, bp: BlastParams, t):
    """Borehole pressure (Pa) at time ``t`` (s)."""
    if spec.pulse == "exponential":
        return pulse_exponential(t, bp.p_max, bp.decay)
    if spec.pulse == "table":
        p = jnp.interp(t, bp.table_time, bp.table_pressure)
        return jnp.where((t >= bp.table_time[0]) & (t <= bp.table_time[-1]), p, 0.0)
    return jnp.zeros((), bp.p_max.dtype)


def radial_normal(bp: BlastParams, position):
    """(N,3) unit vectors from the borehole axis to ``position`` (zero on the axis itself)."""
    rel = position - bp.axis_point[None, :]
    d = bp.axis_direction[None, :]
    return safe_normalize(rel - jnp.sum(rel * d, axis=1, keepdims=True) * d)


def pressure_force(spec: BlastSpec, bp: BlastParams, position, t):
    """(N,3) N: P(t) A_i n_i."""
    return pressure(spec, bp, t) * bp.wall_area[:, None] * radial_normal(bp, position)


def applied(spec: BlastSpec, bp: BlastParams, position, t):
    """(pressure force (N,3), support force (N,3)) at time ``t``: applied loads."""
    if spec.pulse is None:
        f_p = jnp.zeros_like(position)
    else:
        f_p = pressure_force(spec, bp, position, t)
    return f_p, bp.support.astype(position.dtype)


def dashpot(bp: BlastParams, velocity):
    """(N,3) N: -C_i v_i, i.e. -(rho c_p A v_n m + rho c_s A v_t) summed over a particle's faces (a corner
    particle has two or three), zero off the boundary."""
    return -jnp.einsum("nij,nj->ni", bp.dashpot_matrix, velocity)


def outside(bp: BlastParams, position):
    """(N,) bool: centres outside the flight box."""
    return jnp.any((position < bp.flight_low[None, :]) | (position > bp.flight_high[None, :]), axis=1)


def init_state(spec: BlastSpec, bp: BlastParams, position) -> BlastState:
    zero = jnp.zeros((), position.dtype)
    frozen = outside(bp, position) if spec.flight else jnp.zeros(position.shape[:1], bool)
    return BlastState(zero, zero, zero, frozen, jnp.zeros(position.shape[:1], position.dtype), zero, zero, zero, zero)
