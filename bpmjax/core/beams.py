"""Co-rotational Euler–Bernoulli beams between spheres, and their breakage.

Kinematics (docs/physics.md): chord n = (x_j - x_i)/L, axial strain
eps = (L - L0)/L0, end rotations theta_k = rotation vector taking n to the end
tangent t_k = R(q_k) a_k (a_k: the reference chord stored in body frame k), and
twist phi = signed angle about n between the two ends' perpendiculars after each
is transported back onto the chord (rotated by -theta_k).  Rigid motions change
none of these, so they load nothing (objectivity).

Energy of one beam (matrix displacement method, Euler–Bernoulli)::

    U = 1/2 (E A / L0) (L - L0)^2
      + (2 E I / L0) (|theta_i|^2 + theta_i . theta_j + |theta_j|^2)
      + 1/2 (G J / L0) phi^2

with d = beta L0, A = pi d^2/4, I = pi d^4/64, J = 2 I, G = E / (2 (1 + nu)).
Loads are exactly minus the derivatives of U: they are obtained by one reverse
pass (``jax.vjp``) of the per-beam energies, weighted by (1 - damage), with
respect to positions and to small lab-frame rotations of each particle.  This is
exact by construction (no hand-derived Jacobian to get wrong), costs one
backward pass, and differentiates again for calibration gradients.

Breakage (Kun & Herrmann 1996): p = (max(eps,0)/eps_th)^2 + max(|theta_i|,|theta_j|)/theta_th,
a beam breaks irreversibly when p >= 1 (hard mode), or accumulates damage
D = max(D, sigmoid((p - 1)/tau)) in the soft mode, whose limit tau -> 0 is the hard one.
A third mode, "straight_through", runs the hard model forward and differentiates it as
if it were the soft one (the calibration's default: its forward run is the truth); see
``effective_damage``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from bpmjax.core import quaternion as quat
from bpmjax.core.safemath import safe_norm, safe_sqrt


class BeamKinematics(NamedTuple):
    strain: jnp.ndarray  # (B,) axial strain
    theta_i: jnp.ndarray  # (B,3) rad, rotation of end i relative to the chord
    theta_j: jnp.ndarray  # (B,3)
    twist: jnp.ndarray  # (B,) rad
    length: jnp.ndarray  # (B,) m


class BeamSection(NamedTuple):
    axial: jnp.ndarray  # (B,) E A / L0, N/m
    bending: jnp.ndarray  # (B,) E I / L0, N m
    torsion: jnp.ndarray  # (B,) G J / L0, N m


def section(params, topo) -> BeamSection:
    """Stiffness constants of every beam from the parameters (computed in the step)."""
    m = topo.beam_material
    E = params.beam_youngs_modulus[m]
    nu = params.beam_poisson[m]
    L0 = topo.beam_length0
    d = params.diameter_ratio[m] * L0
    A = jnp.pi * d**2 / 4.0
    inertia = jnp.pi * d**4 / 64.0
    G = E / (2.0 * (1.0 + nu))
    return BeamSection(axial=E * A / L0, bending=E * inertia / L0, torsion=G * 2.0 * inertia / L0)


def kinematics(topo, position, quaternion, drot=None) -> BeamKinematics:
    """Beam deformation measures. ``drot`` (N,3): an extra small lab rotation per
    particle (zero in use; the variable that torques are the gradient against)."""
    i, j = topo.beam_i, topo.beam_j
    qi, qj = quaternion[i], quaternion[j]
    ti = quat.rotate(qi, topo.beam_axis_i)
    tj = quat.rotate(qj, topo.beam_axis_j)
    ui = quat.rotate(qi, topo.beam_perp_i)
    uj = quat.rotate(qj, topo.beam_perp_j)
    if drot is not None:
        ri, rj = drot[i], drot[j]
        ti = ti + jnp.cross(ri, ti)
        tj = tj + jnp.cross(rj, tj)
        ui = ui + jnp.cross(ri, ui)
        uj = uj + jnp.cross(rj, uj)
    chord = position[j] - position[i]
    length = safe_norm(chord)
    n = chord / jnp.where(length > 0, length, 1.0)[:, None]
    strain = (length - topo.beam_length0) / topo.beam_length0
    theta_i = quat.rotation_vector_between(n, ti)
    theta_j = quat.rotation_vector_between(n, tj)
    pi_ = quat.rotate_by_vector(-theta_i, ui)
    pj_ = quat.rotate_by_vector(-theta_j, uj)
    twist = jnp.arctan2(jnp.sum(n * jnp.cross(pi_, pj_), -1), jnp.sum(pi_ * pj_, -1))
    return BeamKinematics(strain, theta_i, theta_j, twist, length)


def energies(sec: BeamSection, topo, kin: BeamKinematics):
    """Per-beam strain energy U (B,), J."""
    dL = kin.strain * topo.beam_length0
    ti, tj = kin.theta_i, kin.theta_j
    bend = jnp.sum(ti * ti + ti * tj + tj * tj, axis=-1)
    return 0.5 * sec.axial * dL**2 + 2.0 * sec.bending * bend + 0.5 * sec.torsion * kin.twist**2


def weibull_factors(u, modulus):
    """Mean-one Weibull factors from uniform draws u in (0,1): (-ln(1-u))^(1/m) / Gamma(1+1/m)."""
    inv = 1.0 / modulus
    return (-jnp.log1p(-u)) ** inv / jnp.exp(jax.scipy.special.gammaln(1.0 + inv))


def thresholds(spec, params, topo):
    """Per-beam strain and angle thresholds (B,), with disorder when the spec asks for it."""
    m = topo.beam_material
    eps_th = params.strain_threshold[m]
    ang_th = params.angle_threshold[m]
    if spec.disorder:
        wm = params.weibull_modulus[m]
        eps_th = eps_th * weibull_factors(topo.beam_u_strain, wm)
        ang_th = ang_th * weibull_factors(topo.beam_u_angle, wm)
    return eps_th, ang_th


def breakage_measure(spec, params, topo, kin: BeamKinematics):
    """Kun–Herrmann p_b (B,): >= 1 means broken."""
    eps_th, ang_th = thresholds(spec, params, topo)
    ti2 = jnp.sum(kin.theta_i**2, -1)
    tj2 = jnp.sum(kin.theta_j**2, -1)
    if spec.twist_in_angle:
        ti2 = ti2 + kin.twist**2
        tj2 = tj2 + kin.twist**2
    # max(|theta_i|, |theta_j|) = sqrt(max(|theta_i|^2, |theta_j|^2)): one safe sqrt
    ang = safe_sqrt(jnp.maximum(ti2, tj2))
    tension = jnp.maximum(kin.strain, 0.0) / eps_th
    return tension**2 + ang / ang_th


def update_damage(spec, params, damage, p):
    """Irreversible damage update from the breakage measure."""
    if spec.breakage == "off":
        return damage
    if spec.breakage == "hard":
        return jnp.maximum(damage, (p >= 1.0).astype(damage.dtype))
    # soft, and straight_through: the running maximum of the smooth step (for straight_through
    # it is the bookkeeping of the smooth model; ``effective_damage`` turns it into the hard one)
    step = jax.nn.sigmoid((p - 1.0) / params.soft_temperature)
    return jnp.maximum(damage, step)


def effective_damage(spec, damage):
    """The damage that weights the beams' loads (B,).

    "straight_through": the stored damage S is the soft model's running max of
    sigmoid((p - 1)/tau); S >= 1/2 exactly when p has reached 1 (sigmoid is monotone), so
    (S >= 1/2) is the hard model's broken mask, and adding S - stop_gradient(S) (zero)
    gives it the soft model's derivative. Two other designs were tried and dropped (docs/design.md):
    a stored hard mask with max(D, hard + s - sg(s)) loses the gradient (a broken beam ties at 1
    and max halves the cotangent every step), and D + (1 - sg(D)) (hard + s - sg(s)) sums the
    smooth step's derivative over every step, a backward pass with no forward counterpart.
    """
    if spec.breakage == "straight_through":
        return (damage >= 0.5).astype(damage.dtype) + (damage - jax.lax.stop_gradient(damage))
    return damage


def broken_count(spec, damage):
    """Broken beams (hard, straight_through) or the sum of damage (soft): () float."""
    if spec.breakage == "straight_through":
        return jnp.sum(damage >= 0.5).astype(damage.dtype)
    return jnp.sum(damage)


def loads(spec, params, topo, position, quaternion, damage):
    """Beam forces and torques on every particle, the new damage and the beam energy.

    Returns (force (N,3) N, torque (N,3) N m, damage (B,), energy () J).
    Damage is updated from the current configuration first, so a beam that breaks
    in this step carries nothing in it.
    """
    sec = section(params, topo)
    n = position.shape[0]
    drot0 = jnp.zeros((n, 3), position.dtype)

    def per_beam(x, drot):
        kin = kinematics(topo, x, quaternion, drot)
        return energies(sec, topo, kin), kin

    u, pullback, kin = jax.vjp(per_beam, position, drot0, has_aux=True)
    damage = update_damage(spec, params, damage, breakage_measure(spec, params, topo, kin))
    weight = 1.0 - effective_damage(spec, damage)
    grad_x, grad_rot = pullback(weight)
    return -grad_x, -grad_rot, damage, jnp.sum(weight * u)
