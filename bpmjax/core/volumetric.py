"""An optional many-body volumetric term per particle (beyond the seed paper; off unless configured).

Why: a network of thin beams is close to a central-force network, and on bonded packings its
Poisson's ratio stays at 0.12-0.19 for stiff diameter ratios (docs/benchmarks.md), below the
0.22-0.30 of granites and marbles.  A term that stiffens volume changes only raises the bulk modulus K
and leaves the shear modulus G unchanged to first order, so nu = (3K - 2G)/(2(3K + G)) rises.
Many-body terms of this kind are a known extension of lattice and bonded-particle models; this one is
written for this code, and documented in docs/physics.md ("Volumetric term").

Per particle i, from its intact bonded neighbours (weights w_b = 1 - damage of beam b):

    A_i = sum_b w_b X_b X_b^T          X_b: the rest chord from i to its neighbour (fixed)
    B_i = sum_b w_b x_b X_b^T          x_b: the current chord
    F_i = B_i A_i^-1                   least-squares deformation gradient of i's neighbourhood
    J_i = det F_i = det B_i / det A_i

and the energy

    U = sum_i 1/2 K_v,i V_i g_i (J_i - 1)^2,     K_v,i = kappa_m E_b,m   (m: the particle's material)

with V_i = 4/3 pi R_i^3 the particle's own volume and kappa = ``volumetric_stiffness`` (dimensionless,
per material).  Choices, and why:

* K_v = kappa E_b: every stiffness of the model stays proportional to the beam modulus, so the
  calibration's similarity scaling E_b -> lambda E_b (stresses x lambda) stays exact.
* V_i the sphere volume, not a Voronoi share: local, fixed, no tessellation of the specimen's
  boundary.  Under an affine deformation every J_i = det F, so the term adds to the bulk modulus
  exactly Delta K = kappa E_b sum_i g_i V_i / V (and nothing to the shear modulus): Delta K = kappa E_b phi
  for a packing of solid fraction phi whose neighbourhoods all pass the gate.
* (J - 1)^2, not (ln J)^2: the same to second order, and finite for any J (an inverted
  neighbourhood, J <= 0, cannot make it infinite).
* The rest chords are the beams' reference chords stored in each particle's body frame
  (``beam_axis_i``, ``beam_axis_j`` times ``beam_length0``), taken as fixed vectors: J is unchanged
  when every X_b of a particle is rotated alike (det of a rotation is 1), and unchanged by a rigid
  motion of the current positions (B -> R B).  The particles' orientations do not enter: the term
  puts no torque on a particle, and its forces sum to zero with zero total moment (U is invariant
  under rigid motions).
* J - 1 is computed without cancellation: with D = B - A = sum_b w_b (x_b - X_b) X_b^T,
  det(A + D) - det A = <cof A, D> + <cof D, A> + det D exactly (3 x 3), so float32 keeps its
  relative precision at small strains.
* The gate g_i = smoothstep of r_i = det A_i / (tr A_i / 3)^3 in [0, 1] (1 for an isotropic
  neighbourhood, 0 for coplanar or fewer than three neighbours) between ``GATE_LOW`` and
  ``GATE_HIGH``: a particle without three non-coplanar intact neighbours contributes nothing (no NaN
  in values or gradients: the division is guarded twice), and as soft damage removes neighbours the
  term fades out continuously (C1).  A depends on the weights only, not on the positions, so with the
  damage fixed U is a polynomial of degree 6 in the positions.
* Breakage stays the beams' (Kun-Herrmann measure); the term only weakens as beams break.  In the
  hard mode a break changes A_i at once, so J_i jumps; the energy of the particle may then go up or
  down (the beam's own energy is released at the same time).

Forces are -dU/dx by automatic differentiation (``jax.value_and_grad``) with the damage held
fixed, as the beams' loads are; the cost is measured in docs/benchmarks.md.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

#: the gate's ramp in r = det A / (tr A / 3)^3: no contribution below GATE_LOW, full above GATE_HIGH.
#: Measured on the calibration specimen (412 spheres, 1449 beams, gap tolerance 0.2): r has its 1st
#: percentile at 0.08 and its median at 0.85; 4 spheres (two beams each) have r = 0, every other r > 0.05.
#: A particle with nearly coplanar neighbours has r near 0, and its J (det B / det A with a small det A)
#: would be a stiff, noisy measure.
GATE_LOW = 0.01
GATE_HIGH = 0.05


class Neighbourhood(NamedTuple):
    """Per-particle quantities of the term (N,)."""

    j_minus_one: jnp.ndarray  # J - 1 (0 where the gate is closed)
    gate: jnp.ndarray  # g in [0, 1]
    shape: jnp.ndarray  # r = det A / (tr A / 3)^3 in [0, 1]
    energy: jnp.ndarray  # J, 1/2 K_v V g (J - 1)^2


def rest_chords(topo):
    """The rest chord of every beam seen from each end, (B,3) each: end i -> j, and end j -> i."""
    length = topo.beam_length0[:, None]
    return length * topo.beam_axis_i, -length * topo.beam_axis_j


def _cofactor(m):
    """Cofactor matrices of (N,3,3): rows r1 x r2, r2 x r0, r0 x r1 (det m = r0 . (r1 x r2))."""
    r0, r1, r2 = m[:, 0], m[:, 1], m[:, 2]
    return jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=1)


def _det(m):
    return jnp.sum(m[:, 0] * jnp.cross(m[:, 1], m[:, 2]), axis=-1)


def _smoothstep(t):
    t = jnp.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def neighbourhoods(params, topo, position, weight) -> Neighbourhood:
    """J - 1, the gate and the energy of every particle at ``position`` (N,3) with beam weights (B,)."""
    n = position.shape[0]
    i, j = topo.beam_i, topo.beam_j
    xi, xj = rest_chords(topo)
    chord = position[j] - position[i]
    ui, uj = chord - xi, -chord - xj  # chord displacements seen from each end
    w = weight[:, None, None]

    def gather(a_i, a_j):  # sum over the beams of each particle of the (B,3,3) terms of its ends
        return jax.ops.segment_sum(jnp.concatenate([a_i, a_j]), jnp.concatenate([i, j]), num_segments=n)

    outer = lambda a, b: w * a[:, :, None] * b[:, None, :]  # noqa: E731
    A = gather(outer(xi, xi), outer(xj, xj))
    D = gather(outer(ui, xi), outer(uj, xj))
    det_a = _det(A)
    tr_a = A[:, 0, 0] + A[:, 1, 1] + A[:, 2, 2]
    scale = (tr_a / 3.0) ** 3
    has = scale > 0
    shape = jnp.where(has, det_a / jnp.where(has, scale, 1.0), 0.0)
    gate = _smoothstep((shape - GATE_LOW) / (GATE_HIGH - GATE_LOW))
    ok = shape > GATE_LOW  # then det A > 0: the double where keeps values and gradients finite elsewhere
    # det(A + D) - det(A), exactly, without the cancellation of det B - det A
    dvol = jnp.sum(_cofactor(A) * D, axis=(1, 2)) + jnp.sum(_cofactor(D) * A, axis=(1, 2)) + _det(D)
    jm1 = jnp.where(ok, dvol / jnp.where(ok, det_a, 1.0), 0.0)
    mat = topo.particle_material
    k_v = params.volumetric_stiffness[mat] * params.beam_youngs_modulus[mat]
    volume = (4.0 / 3.0) * jnp.pi * topo.radius**3
    energy = 0.5 * k_v * volume * gate * jm1**2
    return Neighbourhood(jm1, gate, shape, energy)


def energy(params, topo, position, weight):
    """Total energy of the term (J)."""
    return jnp.sum(neighbourhoods(params, topo, position, weight).energy)


def loads(params, topo, position, weight):
    """(force (N,3) N, energy () J): force = -dU/dx with the beam weights held fixed."""
    e, grad = jax.value_and_grad(energy, argnums=2)(params, topo, position, weight)
    return -grad, e
